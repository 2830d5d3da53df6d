"""Route modules, one per resource; ``server.main`` includes them under ``/api/v1``."""
