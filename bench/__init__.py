"""Benchmarks of the ppsr control loop (``make bench`` runs :mod:`bench.run`)."""
