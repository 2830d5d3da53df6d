"""HTTP API: dependency aliases (``deps``) and one router module per resource (``routes``)."""
