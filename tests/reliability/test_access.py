"""Access: every route needs the token (generated from ``app.routes``), loopback by default,
CORS off by default.

One test per HTTP route (``http_route``: every method of every route the app serves, the
``/viewer`` routes included) and per websocket route (``ws_route``): without a token and with a
wrong one the answer is 401 (websockets: closed with 1008 before the handshake completes, or an
HTTP 401/403 denial), while the right token gets past the check (so the refusal is the check's
doing, not a broken route). Public: the health probe and the API documentation only.
"""

from __future__ import annotations

import base64
import concurrent.futures
from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient
from reliability_support import AUTH, PUBLIC_PATHS, TOKEN, WRONG_TOKEN, Route
from starlette.testclient import WebSocketDenialResponse
from starlette.websockets import WebSocketDisconnect

from server.config import Settings, is_loopback_host
from server.main import create_app
from server.store import Store

WRONG_HEADERS = [
    {},
    {"Authorization": f"Bearer {WRONG_TOKEN}"},
    {"Authorization": f"Bearer {TOKEN}x"},
    {"Authorization": f"Bearer {TOKEN[:-1]}"},
    {"Authorization": f"Bearer {TOKEN.upper()}"},
    {"Authorization": f"Basic {base64.b64encode(f'operator:{TOKEN}'.encode()).decode()}"},
    {"Authorization": TOKEN},
    {"Authorization": "Bearer"},
    {"Authorization": "Bearer "},
]
FOREIGN_ORIGIN = "http://evil.example"
WS_POLICY_CLOSE = 1008


@pytest.fixture(scope="module")
def access_client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """The app as ``ppsr serve`` runs it (default Settings apart from the token and data dir:
    viewer on, CORS off)."""
    data_dir = tmp_path_factory.mktemp("access") / "data"
    store = Store.open(data_dir)
    app = create_app(Settings(data_dir=data_dir, token=TOKEN), store=store)
    try:
        with TestClient(app, raise_server_exceptions=False) as client:
            yield client
    finally:
        store.close()


@pytest.fixture
def client(access_client: TestClient) -> Iterator[TestClient]:
    access_client.cookies.clear()
    before = access_client.app.state.internal_errors
    yield access_client
    access_client.cookies.clear()
    assert access_client.app.state.internal_errors == before, "a request reached the 500 handler"


def _request(client: TestClient, route: Route, headers: dict[str, str], **kw):
    body = {"json": {}} if route.method in {"POST", "PUT", "PATCH", "DELETE"} else {}
    return client.request(route.method, route.concrete_path(), headers=headers, **body, **kw)


def _viewer_login(client: TestClient) -> None:
    """Visit the viewer page with ``?token=`` once: 303 and the HttpOnly cookie."""
    r = client.get(f"/viewer/?token={TOKEN}", follow_redirects=False)
    assert r.status_code == 303, r.text[:200]
    assert "httponly" in r.headers["set-cookie"].lower()


def _is_api(route: Route) -> bool:
    return route.path.startswith("/api/")


# --- HTTP ---------------------------------------------------------------------------------


def test_route_refuses_missing_and_wrong_tokens(client: TestClient, protected_route: Route):
    http_route = protected_route
    for headers in WRONG_HEADERS:
        r = _request(client, http_route, headers, follow_redirects=True)
        assert r.status_code == 401, (http_route.label, headers, r.status_code, r.text[:200])
        if _is_api(http_route):
            assert r.headers["www-authenticate"] == "Bearer"
            assert r.json()["detail"]["code"] == "unauthorized"
    # A token in the query string is not a credential for the API (it would land in logs).
    if _is_api(http_route):
        r = _request(client, http_route, {}, params={"token": TOKEN})
        assert r.status_code == 401, r.text[:200]


def test_route_accepts_the_token(client: TestClient, http_route: Route) -> None:
    """Control for the test above: the right token is not refused (401/403)."""
    if http_route.public:
        r = _request(client, http_route, {})
        assert r.status_code == 200, r.text[:200]
        return
    if _is_api(http_route):
        r = _request(client, http_route, AUTH)
    else:  # the viewer takes ?token= once and then its cookie
        _viewer_login(client)
        r = _request(client, http_route, {}, follow_redirects=True)
    assert r.status_code not in (401, 403), (http_route.label, r.status_code, r.text[:200])


def test_wrong_viewer_cookie_is_refused(client: TestClient, cookie_route: Route) -> None:
    client.cookies.set("ppsr_viewer", base64.b64encode(WRONG_TOKEN.encode()).decode())
    r = _request(client, cookie_route, {}, follow_redirects=True)
    assert r.status_code == 401, r.text[:200]


def test_token_is_checked_before_the_body_is_parsed(client: TestClient, body_route: Route):
    for body in (b"{not json", b"[" * 5000 + b"]" * 5000):
        r = client.request(
            body_route.method,
            body_route.concrete_path(),
            content=body,
            headers={"Content-Type": "application/json"},
        )
        assert r.status_code == 401, (body_route.label, r.status_code, r.text[:200])


# --- websockets ---------------------------------------------------------------------------


def _ws_outcome(client: TestClient, path: str, headers: dict[str, str]) -> str:
    """``"connected"`` (accepted, and a first frame received), or ``"refused <code>"``.

    The viewer relay may still be forwarding Viser frames when the test client leaves; the
    client then cancels it (``CancelledError`` on exit), which still means it was accepted.
    """
    accepted = False
    try:
        with client.websocket_connect(path, headers=headers, subprotocols=_subprotocols()) as ws:
            accepted = True
            message = ws.receive()
            assert message["type"] == "websocket.send", message
            return "connected"
    except WebSocketDisconnect as exc:
        return "connected" if accepted else f"refused {exc.code}"
    except WebSocketDenialResponse as exc:
        return f"refused {exc.status_code}"
    except concurrent.futures.CancelledError:
        if accepted:
            return "connected"
        raise


def _subprotocols() -> list[str]:
    import viser

    return [f"viser-v{viser.__version__}"]


def _refused(outcome: str) -> bool:
    return outcome in (f"refused {WS_POLICY_CLOSE}", "refused 401", "refused 403")


@pytest.mark.timeout(60)
def test_websocket_refuses_missing_and_wrong_tokens(client: TestClient, ws_route: Route) -> None:
    path = ws_route.concrete_path()
    attempts = [(path, h) for h in WRONG_HEADERS]
    attempts += [(f"{path}?token={WRONG_TOKEN}", {}), (f"{path}?token=", {})]
    for url, headers in attempts:
        for origin in ({}, {"Origin": "http://testserver"}):
            outcome = _ws_outcome(client, url, {**headers, **origin})
            assert _refused(outcome), (ws_route.label, url, headers, outcome)


@pytest.mark.timeout(60)
def test_websocket_accepts_the_token(client: TestClient, ws_route: Route) -> None:
    """Control: the right credential connects (header or ?token= for the API stream, the
    cookie from the viewer page with the page's own Origin for the viewer)."""
    path = ws_route.concrete_path()
    if path.startswith("/api/"):
        assert _ws_outcome(client, path, AUTH) == "connected"
        assert _ws_outcome(client, f"{path}?token={TOKEN}", {}) == "connected"
    else:
        _viewer_login(client)
        outcome = _ws_outcome(client, path, {"Origin": "http://testserver"})
        assert outcome == "connected", outcome


@pytest.mark.timeout(60)
def test_websocket_with_cookie_refuses_a_foreign_origin(client: TestClient, ws_route: Route):
    """A page on another site cannot ride the viewer cookie (cross-site websocket hijacking)."""
    _viewer_login(client)
    for origin in (FOREIGN_ORIGIN, "null", "http://testserver.evil.example", "https://testserver"):
        outcome = _ws_outcome(client, ws_route.concrete_path(), {"Origin": origin})
        assert _refused(outcome), (ws_route.label, origin, outcome)


# --- defaults: loopback, CORS off ---------------------------------------------------------


def test_default_settings_bind_to_loopback() -> None:
    s = Settings()
    assert s.host == "127.0.0.1"
    assert is_loopback_host(s.host)
    assert s.cors_origins == []
    assert s.token_generated  # no PPSR_TOKEN: generated, printed once by ppsr serve


def test_serve_cli_defaults_to_loopback() -> None:
    import argparse

    from ppsr_cli import serve

    parser = argparse.ArgumentParser()
    serve.add_arguments(parser)
    args = parser.parse_args([])
    assert args.host in (None, "127.0.0.1")
    host = args.host if args.host is not None else Settings().host
    assert is_loopback_host(host)


def test_non_loopback_bind_needs_an_explicit_token() -> None:
    with pytest.raises(ValueError, match="PPSR_TOKEN"):
        Settings(host="0.0.0.0")
    assert Settings(host="0.0.0.0", token=TOKEN).host == "0.0.0.0"


def test_cors_headers_absent_by_default(client: TestClient, http_route: Route) -> None:
    path = http_route.concrete_path()
    preflight = client.options(
        path,
        headers={
            "Origin": FOREIGN_ORIGIN,
            "Access-Control-Request-Method": http_route.method,
            "Access-Control-Request-Headers": "authorization, content-type",
        },
    )
    assert preflight.status_code < 500
    r = _request(client, http_route, {**AUTH, "Origin": FOREIGN_ORIGIN})
    for resp in (preflight, r):
        cors = {k for k in resp.headers if k.lower().startswith("access-control-")}
        assert not cors, (http_route.label, dict(resp.headers))


def test_cors_when_configured_allows_only_the_listed_origin(tmp_path) -> None:
    """Control for the test above: the check can see CORS headers when they are there."""
    allowed = "http://dashboard.example:8080"
    settings = Settings(data_dir=tmp_path / "d", token=TOKEN, cors_origins=[allowed], viewer=False)
    with TestClient(create_app(settings)) as c:
        ok = c.get("/api/v1/health", headers={"Origin": allowed})
        assert ok.headers.get("access-control-allow-origin") == allowed
        foreign = c.get("/api/v1/health", headers={"Origin": FOREIGN_ORIGIN})
        assert "access-control-allow-origin" not in foreign.headers


def test_public_paths_are_only_health_and_docs(client: TestClient) -> None:
    """Every route answering 200 without a token is in PUBLIC_PATHS."""
    from reliability_support import app_routes

    open_routes = set()
    for route in app_routes(client.app):
        if route.kind != "http":
            continue
        r = _request(client, route, {}, follow_redirects=True)
        if r.status_code not in (401, 403):
            open_routes.add(route.path)
    assert open_routes <= PUBLIC_PATHS, open_routes - PUBLIC_PATHS
