"""The /viewer proxy: token gate, cookie, Origin check, websocket relay, share requests."""

from __future__ import annotations

import base64
import time

import httpx
import pytest
import viser
import websockets
from fastapi import FastAPI
from websockets.sync.client import connect

from ppsr_core.errors import InvalidInputError, ViewerStateError
from server.viewer import (
    UPSTREAM_KEY_HEADER,
    ViewerProxy,
    ViewerRuntime,
    fixed_token_check,
    mount_viewer,
)
from server.viewer.wire import decode_server_frame, encode_client_message
from tests.polling import wait_for

PROTOCOL = f"viser-v{viser.__version__}"


def _client(live, cookie: str | None = None) -> httpx.Client:
    cookies = None if cookie is None else {"ppsr_viewer": cookie}
    return httpx.Client(
        base_url=live.base_url, trust_env=False, follow_redirects=False, cookies=cookies
    )


def _cookie(live) -> str:
    return base64.urlsafe_b64encode(live.token.encode()).decode()


def _camera_message() -> bytes:
    return encode_client_message(
        "ViewerCameraMessage",
        wxyz=(1.0, 0.0, 0.0, 0.0),
        position=(0.0, -1.0, 0.5),
        fov=1.0,
        near=0.01,
        far=100.0,
        image_height=480,
        image_width=640,
        look_at=(0.0, 0.0, 0.0),
        up_direction=(0.0, 0.0, 1.0),
    )


# --- HTTP ---------------------------------------------------------------------------------


def test_no_token_is_refused_with_an_error_page(live_viewer):
    with _client(live_viewer) as c:
        r = c.get("/viewer/")
    assert r.status_code == 401
    assert "access token" in r.text.lower()
    assert "set-cookie" not in r.headers
    assert "Viser client" not in r.text


def test_wrong_token_is_refused_and_sets_no_cookie(live_viewer):
    with _client(live_viewer) as c:
        r = c.get("/viewer/", params={"token": "not-the-token"})
    with _client(live_viewer, cookie="bm90LXRoZS10b2tlbg==") as c:
        r_cookie = c.get("/viewer/")
    assert r.status_code == 401
    assert "set-cookie" not in r.headers
    assert r_cookie.status_code == 401
    # The stale cookie is deleted.
    assert "ppsr_viewer=" in r_cookie.headers["set-cookie"]
    assert "max-age=0" in r_cookie.headers["set-cookie"].lower()


def test_token_sets_strict_httponly_cookie_and_redirects_to_clean_url(live_viewer):
    with _client(live_viewer) as c:
        r = c.get("/viewer/", params={"token": live_viewer.token, "darkMode": ""})
    assert r.status_code == 303
    assert r.headers["location"] == "/viewer/?darkMode="
    set_cookie = r.headers["set-cookie"]
    assert set_cookie.startswith("ppsr_viewer=")
    lowered = set_cookie.lower()
    assert "httponly" in lowered
    assert "samesite=strict" in lowered
    assert "path=/viewer" in lowered
    assert live_viewer.token not in r.headers["location"]


def test_cookie_serves_viser_client_through_proxy(live_viewer):
    with _client(live_viewer) as c:
        first = c.get("/viewer/", params={"token": live_viewer.token})
        assert first.status_code == 303
        # httpx keeps the cookie (same host); follow the clean URL.
        r = c.get(first.headers["location"])
    assert r.status_code == 200
    assert "Viser client" in r.text  # the real index.html of viser's build
    assert r.headers["content-type"].startswith("text/html")
    csp = r.headers["content-security-policy"]
    assert "connect-src 'self'" in csp and f"ws://{live_viewer.host}" in csp
    assert "frame-ancestors 'none'" in csp
    assert r.headers["referrer-policy"] == "no-referrer"
    assert r.headers["x-content-type-options"] == "nosniff"


def test_gzip_passthrough_and_identity(live_viewer):
    with _client(live_viewer, cookie=_cookie(live_viewer)) as c:
        gz = c.get("/viewer/", headers={"Accept-Encoding": "gzip"})
        plain = c.get("/viewer/", headers={"Accept-Encoding": "identity"})
    assert gz.headers.get("content-encoding") == "gzip"
    assert "content-encoding" not in plain.headers
    assert gz.content == plain.content  # httpx decodes gzip


def test_bare_prefix_redirects_with_query(live_viewer):
    with _client(live_viewer) as c:
        r = c.get("/viewer", params={"token": "x"})
    assert r.status_code == 307
    assert r.headers["location"] == "/viewer/?token=x"


def test_foreign_websocket_parameter_is_removed(live_viewer):
    own = live_viewer.ws_url
    with _client(live_viewer, cookie=_cookie(live_viewer)) as c:
        foreign = c.get("/viewer/", params={"websocket": "ws://evil.example/"})
        mine = c.get("/viewer/", params={"websocket": own})
    assert foreign.status_code == 303
    assert foreign.headers["location"] == "/viewer/"
    assert mine.status_code == 200  # the client writes its own ws URL into the address bar


def test_missing_file_and_traversal_are_404(live_viewer):
    with _client(live_viewer, cookie=_cookie(live_viewer)) as c:
        missing = c.get("/viewer/no-such-file.js")
        traversal = c.get("/viewer/%2e%2e/%2e%2e/etc/passwd")
    assert missing.status_code == 404
    assert traversal.status_code == 404


def test_viewer_routes_not_in_openapi(live_viewer):
    with _client(live_viewer) as c:
        schema = c.get("/openapi.json").json()
    assert not any(p.startswith("/viewer") for p in schema.get("paths", {}))


# --- websocket ----------------------------------------------------------------------------


def test_foreign_origin_websocket_is_refused(live_viewer):
    before = live_viewer.proxy.stats.refused_websockets
    with pytest.raises(websockets.InvalidStatus) as info:
        connect(
            live_viewer.ws_url,
            origin="http://evil.example",
            subprotocols=[PROTOCOL],
            additional_headers={"Cookie": f"ppsr_viewer={_cookie(live_viewer)}"},
            proxy=None,
            open_timeout=5,
        )
    assert info.value.response.status_code == 403
    assert live_viewer.proxy.stats.refused_websockets == before + 1


def test_missing_origin_or_cookie_websocket_is_refused(live_viewer):
    for origin, headers in (
        (None, {"Cookie": f"ppsr_viewer={_cookie(live_viewer)}"}),
        (live_viewer.base_url, {}),
        (live_viewer.base_url, {"Cookie": "ppsr_viewer=d3Jvbmc="}),
    ):
        with pytest.raises(websockets.InvalidStatus) as info:
            connect(
                live_viewer.ws_url,
                origin=origin,
                subprotocols=[PROTOCOL],
                additional_headers=headers,
                proxy=None,
                open_timeout=5,
            )
        assert info.value.response.status_code == 403


def _open_ws(live):
    return connect(
        live.ws_url,
        origin=live.base_url,
        subprotocols=[PROTOCOL],
        additional_headers={"Cookie": f"ppsr_viewer={_cookie(live)}"},
        proxy=None,
        open_timeout=5,
        max_size=50 * 1024 * 1024,
    )


def test_same_origin_websocket_relays_viser_messages(live_viewer):
    with _open_ws(live_viewer) as ws:
        assert ws.subprotocol == PROTOCOL
        messages = []
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and not any(
            m["type"] == "ThemeConfigurationMessage" for m in messages
        ):
            messages += decode_server_frame(ws.recv(timeout=5))
    themes = [m for m in messages if m["type"] == "ThemeConfigurationMessage"]
    assert themes, [m["type"] for m in messages]
    assert themes[-1]["show_share_button"] is False


def test_share_request_is_dropped_but_other_messages_pass(live_viewer):
    runtime, stats = live_viewer.runtime, live_viewer.proxy.stats
    dropped_before = stats.dropped_share_requests
    refused_before = runtime.refused_share_requests
    with _open_ws(live_viewer) as ws:
        ws.send(encode_client_message("ShareUrlRequest"))
        ws.send(b"\x93\x01\x02\x03")  # msgpack array, not a viser message: dropped
        ws.send(_camera_message())
        # The camera message reached viser: it registers the client after the first one.
        assert wait_for(lambda: len(runtime.server.get_clients()) >= 1)
    assert stats.dropped_share_requests == dropped_before + 1
    assert stats.dropped_invalid_frames >= 1
    assert runtime.refused_share_requests == refused_before  # never reached viser


# --- the runtime (upstream side) ----------------------------------------------------------


def test_direct_connection_to_viser_without_key_is_refused(runtime):
    before = runtime.refused_upstream_connections
    with connect(runtime.ws_url, subprotocols=[PROTOCOL], proxy=None, open_timeout=5) as ws:
        with pytest.raises(websockets.ConnectionClosed) as info:
            ws.recv(timeout=5)
    assert info.value.rcvd is not None and info.value.rcvd.code == 1008
    assert runtime.refused_upstream_connections == before + 1


def test_share_request_reaching_viser_never_opens_a_tunnel(runtime):
    before = runtime.refused_share_requests
    with connect(
        runtime.ws_url,
        subprotocols=[PROTOCOL],
        additional_headers={UPSTREAM_KEY_HEADER: runtime.upstream_key},
        proxy=None,
        open_timeout=5,
    ) as ws:
        ws.recv(timeout=5)  # accepted: the key is right
        ws.send(encode_client_message("ShareUrlRequest"))
        assert wait_for(lambda: runtime.refused_share_requests == before + 1)
    assert runtime.server._share_tunnel is None


def test_later_theme_calls_keep_the_share_button_hidden():
    with ViewerRuntime() as rt:
        rt.server.gui.configure_theme(dark_mode=True, show_share_button=True)
        with connect(
            rt.ws_url,
            subprotocols=[PROTOCOL],
            additional_headers={UPSTREAM_KEY_HEADER: rt.upstream_key},
            proxy=None,
            open_timeout=5,
        ) as ws:
            themes = []
            while not any(m.get("dark_mode") for m in themes):
                themes += [
                    m
                    for m in decode_server_frame(ws.recv(timeout=5))
                    if m["type"] == "ThemeConfigurationMessage"
                ]
    assert themes[-1]["dark_mode"] is True
    assert all(m["show_share_button"] is False for m in themes)


def test_runtime_port_is_the_bound_one_and_loopback_only():
    with pytest.raises(InvalidInputError):
        ViewerRuntime(host="0.0.0.0")
    with pytest.raises(InvalidInputError):
        ViewerRuntime(port=70000)
    rt = ViewerRuntime(port=0)
    with pytest.raises(ViewerStateError):
        _ = rt.port
    with rt:
        assert rt.port > 0
        assert rt.ws_url == f"ws://127.0.0.1:{rt.port}/"
    with pytest.raises(ViewerStateError):
        rt.start()


def test_proxy_rejects_bad_configuration(runtime):
    check = fixed_token_check("t")
    for origins in (["*"], ["evil.example"], ["https://a.example/path"]):
        with pytest.raises(InvalidInputError):
            ViewerProxy(runtime, check, allowed_origins=origins)
    with pytest.raises(InvalidInputError):
        ViewerProxy(runtime, check, prefix="/viewer/")
    with pytest.raises(InvalidInputError):
        fixed_token_check("")
    proxy = mount_viewer(FastAPI(), runtime, check, allowed_origins=["HTTPS://Dash.Example:8443"])
    assert proxy.allowed_origins == frozenset({"https://dash.example:8443"})


def test_token_check_that_raises_fails_closed(runtime):
    def broken(token: str) -> bool:
        raise RuntimeError("boom")

    proxy = ViewerProxy(runtime, broken)
    assert proxy._valid("anything") is False
    assert proxy._valid("") is False
