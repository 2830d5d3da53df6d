"""``GET /health``: public liveness/readiness probe (used by the Docker HEALTHCHECK)."""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from ppsr_core import __version__
from server.api.deps import StoreDep
from server.schemas import HealthPublic

router = APIRouter(tags=["health"])


@router.get(
    "/health",
    response_model=HealthPublic,
    responses={503: {"model": HealthPublic, "description": "The store does not answer."}},
)
def health(store: StoreDep, response: Response) -> HealthPublic:
    """Server status, version and whether the SQLite store answers. No token needed."""
    store_ok = store.ping()
    if not store_ok:
        response.status_code = status.HTTP_503_SERVICE_UNAVAILABLE
    return HealthPublic(
        status="ok" if store_ok else "degraded", version=__version__, store_ok=store_ok
    )
