"""server: FastAPI app, SQLite store, supervision session and the Viser dashboard."""
