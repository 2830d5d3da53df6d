"""Fixtures of the reliability tests: the real app on a temporary store, and the route tables.

The route-driven tests are parametrized from the app itself (``pytest_generate_tests`` below):
the OpenAPI operations (``openapi_operation``, ``body_operation``), every HTTP route in
``app.routes`` (``http_route``) and every websocket route (``ws_route``). A route added to
``server.main.create_app`` is therefore fuzzed, size-limited and access-checked without editing
these tests. The collection-time app is built with explicit Settings and never started: building
it opens nothing (the store opens in the lifespan).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from reliability_support import TOKEN, Route, app_routes, collection_app, openapi_operations

from server.config import Settings
from server.main import create_app
from server.store import Store


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    names = metafunc.fixturenames
    if "openapi_operation" in names:
        ops = openapi_operations(collection_app())
        metafunc.parametrize("openapi_operation", ops, ids=[o.label for o in ops])
    if "body_operation" in names:
        ops = [o for o in openapi_operations(collection_app()) if o.json_body_schema is not None]
        metafunc.parametrize("body_operation", ops, ids=[o.label for o in ops])
    if "body_route" in names:
        ops = [o for o in openapi_operations(collection_app()) if o.json_body_schema is not None]
        routes = [Route("http", o.method, o.path) for o in ops]
        metafunc.parametrize("body_route", routes, ids=[r.label for r in routes])
    if "http_route" in names:
        routes = [r for r in app_routes(collection_app()) if r.kind == "http"]
        metafunc.parametrize("http_route", routes, ids=[r.label for r in routes])
    if "ws_route" in names:
        routes = [r for r in app_routes(collection_app()) if r.kind == "websocket"]
        metafunc.parametrize("ws_route", routes, ids=[r.label for r in routes])


# --- the app under test -------------------------------------------------------------------


@pytest.fixture(autouse=True)
def _clean_ppsr_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """Settings read PPSR_* variables: drop the ones a developer shell may have set."""
    for name in Settings.model_fields:
        monkeypatch.delenv(f"PPSR_{name.upper()}", raising=False)


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    return Settings(data_dir=tmp_path / "data", token=TOKEN)


@pytest.fixture
def store(settings: Settings) -> Iterator[Store]:
    """The store, opened here (not by the lifespan) so the test owns its lifetime."""
    opened = Store.open(settings.data_dir)
    try:
        yield opened
    finally:
        opened.close()


@pytest.fixture
def app(settings: Settings, store: Store) -> FastAPI:
    return create_app(settings, store=store)


@pytest.fixture
def client(app: FastAPI) -> Iterator[TestClient]:
    """A started client (lifespan run); afterwards no request may have reached the 500 handler."""
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c
    assert app.state.internal_errors == 0, "a request reached the catch-all 500 handler"


@pytest.fixture(scope="session")
def fuzz_counts() -> Counter[str]:
    """Generated-and-sent schemathesis cases per operation label, for the session report."""
    return Counter()


_SESSION_COUNTS: list[Counter[str]] = []


@pytest.fixture(scope="session", autouse=True)
def _register_counts(fuzz_counts: Counter[str]) -> None:
    _SESSION_COUNTS.append(fuzz_counts)


def pytest_terminal_summary(terminalreporter: Any) -> None:
    for counts in _SESSION_COUNTS:
        if not counts:
            continue
        terminalreporter.section("reliability: generated cases sent")
        for label, n in sorted(counts.items()):
            terminalreporter.write_line(f"{n:6d}  {label}")
        terminalreporter.write_line(f"{sum(counts.values()):6d}  total")
