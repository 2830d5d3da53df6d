"""The FastAPI application factory. Nothing happens at import time: call :func:`create_app`.

Layout: routers under ``/api/v1`` (``server/api/routes/``), the OpenAPI document at
``/openapi.json`` and Swagger UI at ``/docs`` (both public; every other route needs the bearer
token). ``app.state`` holds ``settings``, ``tokens`` (:class:`~server.auth.TokenRegistry`),
``store`` (:class:`~server.store.Store`, open while the lifespan runs), ``demo_scenario``
(``"paper"`` with ``ppsr serve --demo``, else None), ``started_at`` and ``internal_errors``;
while the lifespan runs also ``plans`` (:class:`~server.plans.PlanProvider`). With
``demo_scenario`` the lifespan first creates the plan named "demo" from it when the store has
none (its id is in the ``server.start`` audit entry).
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import APIRouter, FastAPI
from fastapi.middleware.cors import CORSMiddleware

from ppsr_core import __version__
from server.api.routes import audit, health, plans, registrations
from server.auth import TokenRegistry
from server.config import Settings
from server.errors import BodySizeLimitMiddleware, install_exception_handlers
from server.plans import PlanProvider, ensure_demo_plan
from server.store import SYSTEM_ACTOR, Store, utc_now

API_PREFIX = "/api/v1"

logger = logging.getLogger("ppsr.server")

_DESCRIPTION = """\
Simulation server of the percutaneous puncture surgical robot (PPSR): CT-marker registration,
two-scan planning, dual-channel ILC simulation and online supervision.

Every route except `GET /api/v1/health` needs `Authorization: Bearer <token>` (the token is
`PPSR_TOKEN`, or the one `ppsr serve` printed at start).

Errors: `{"detail": {"code", "message", "details"}}`, except request validation errors (422),
which use FastAPI's list format `{"detail": [{"loc", "msg", "type", "ctx"}]}`.
SI units on the wire (metres, radians, seconds); other units are in the field name (`fre_mm`).
"""


def create_app(
    settings: Settings | None = None,
    *,
    store: Store | None = None,
    demo_scenario: str | None = None,
) -> FastAPI:
    """Build the application.

    Args:
        settings: Server settings; None reads them from the ``PPSR_*`` environment.
        store: An already open store (the CLI opens it to report errors in one line); it is
            then left open at shutdown. None: the lifespan opens ``settings.data_dir``'s store
            and closes it at shutdown.
        demo_scenario: Built-in scenario to preload (``"paper"`` for ``ppsr serve --demo``).

    Returns:
        The app. Run it with its lifespan (uvicorn does; ``with TestClient(app)`` in tests).
    """
    settings = settings if settings is not None else Settings()
    tokens = TokenRegistry(settings.named_tokens())

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        owned = app.state.store is None
        if owned:
            app.state.store = Store.open(settings.data_dir)
        opened: Store = app.state.store
        app.state.started_at = utc_now()
        app.state.plans = PlanProvider(opened)
        demo_plan_id = _demo_plan(app.state.plans, demo_scenario) if demo_scenario else None
        opened.append_audit(
            actor=SYSTEM_ACTOR,
            action="server.start",
            details={
                "version": __version__,
                "demo_scenario": demo_scenario,
                "token_names": list(tokens.names),
                "recovered_simulations": list(opened.recovered_simulation_ids),
                "demo_plan_id": demo_plan_id,
            },
        )
        try:
            yield
        finally:
            if owned:
                opened.close()
                app.state.store = None

    app = FastAPI(
        title="ppsr",
        version=__version__,
        description=_DESCRIPTION,
        lifespan=lifespan,
        openapi_url="/openapi.json",
        docs_url="/docs",
        redoc_url=None,
    )
    app.state.settings = settings
    app.state.tokens = tokens
    app.state.store = store
    app.state.demo_scenario = demo_scenario
    app.state.started_at = None
    app.state.plans = None
    install_exception_handlers(app)

    api = APIRouter(prefix=API_PREFIX)
    api.include_router(health.router)
    api.include_router(registrations.router)
    api.include_router(audit.router)
    api.include_router(plans.router)
    app.include_router(api)

    # Added last = outermost: CORS headers also go on 413 answers.
    app.add_middleware(BodySizeLimitMiddleware, max_body_bytes=settings.max_body_bytes)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=list(settings.cors_origins),
            allow_methods=["GET", "POST", "PATCH", "DELETE"],
            allow_headers=["Authorization", "Content-Type"],
        )
    return app


def _demo_plan(provider: PlanProvider, scenario: str) -> str | None:
    """Id of the plan named "demo" (``ppsr serve --demo``), built from ``scenario`` if none
    exists yet. A scenario that fails to build is logged, never fatal."""
    from ppsr_core.errors import PPSRError

    try:
        record, created = ensure_demo_plan(provider, scenario)
    except PPSRError as exc:
        logger.error("demo plan (%s) not created: %s", scenario, exc)
        return None
    if created:
        logger.info("demo plan %s created from scenario %r", record.id, scenario)
    return record.id
