"""The dashboard in a real browser: Debian's Chromium (Playwright) against the real server.

Token handling, websocket connection, refusals (no token, foreign Origin), no share button,
and WebGL rendering of the robot. Artifacts in ``tests/artifacts/`` (gitignored):
``viewer.png`` (the dashboard as the operator sees it), ``viewer_scene.png`` (panel folded,
the image the robot check reads) and ``viewer_metrics.json`` (seconds per stage).

Software GL is slow here (a frame can take seconds on two shared cores), so the tests share
one loaded page and the rendering test runs first: once the scene has faded in, the DOM
checks of the others are quick.
"""

from __future__ import annotations

import io
import json
import re
import time
from collections.abc import Iterator

import numpy as np
import pytest
import viser
from PIL import Image
from scipy import ndimage

from .conftest import (
    ARTIFACTS_DIR,
    OPEN_WEBSOCKET_JS,
    VIEWPORT,
    LiveServer,
    LoadedViewer,
    open_viewer,
    read_workphase,
    wait_for_render,
)

pytestmark = [pytest.mark.browser, pytest.mark.timeout(150)]

PROTOCOL = f"viser-v{viser.__version__}"
COOKIE = "ppsr_viewer"


@pytest.fixture(scope="module")
def viewer(browser, live_server: LiveServer) -> Iterator[LoadedViewer]:
    """One context + page with the viewer loaded, shared by the tests of this module."""
    context = browser.new_context(viewport=VIEWPORT)
    context.set_default_timeout(15_000)
    try:
        loaded = open_viewer(context, live_server)
        yield loaded
        ARTIFACTS_DIR.mkdir(parents=True, exist_ok=True)
        metrics = {k: round(v, 4) for k, v in loaded.timings_s.items()}
        (ARTIFACTS_DIR / "viewer_metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    finally:
        context.close()


def _solid_fraction(png: bytes, exclude: list[dict[str, float]]) -> float:
    """Fraction of the view (outside ``exclude`` boxes) covered by solid non-white regions.

    Pixels darker than light grey (luminance < 150), eroded by a 5x5 square so that grid lines,
    axes and label text (1-3 px strokes) vanish and only filled shapes (meshes) remain.
    """
    luminance = np.asarray(Image.open(io.BytesIO(png)).convert("L"))
    keep = np.ones(luminance.shape, dtype=bool)
    for box in exclude:
        x0, y0 = max(0, int(box["x"])), max(0, int(box["y"]))
        x1, y1 = int(box["x"] + box["width"]) + 1, int(box["y"] + box["height"]) + 1
        keep[y0:y1, x0:x1] = False
    solid = ndimage.binary_erosion((luminance < 150) & keep, structure=np.ones((5, 5)))
    return float(np.mean(solid[keep]))


def test_webgl_renders_the_robot(viewer: LoadedViewer) -> None:
    page = viewer.page
    steps = _Steps(viewer.timings_s)
    # The idle camera frames the robot and the needle tip (no zoom needed).
    wait_for_render(page)
    render_s = steps.mark("render")
    # Viser logs its WebGL probe: "WebGL support: true, renderer: ANGLE (... SwiftShader ...)".
    probe = [m for m in viewer.console if m.startswith("WebGL support:")]
    assert probe and probe[0].startswith("WebGL support: true"), probe
    renderer = probe[0].partition("renderer: ")[2]
    box = page.locator('canvas[data-engine^="three.js"]').bounding_box()
    assert box is not None and box["width"] == VIEWPORT["width"]
    steps.mark("canvas_checks")

    ARTIFACTS_DIR.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS_DIR / "viewer.png"))  # as the operator sees it
    steps.mark("screenshot")

    # At 800x500 the dashboard's panel covers most of the robot: fold it (an overlay: the 3D
    # view is not redrawn) and look at the scene alone. A DOM click event, not a mouse click:
    # under software GL every frame takes seconds and Playwright's actionability checks wait
    # for frames.
    fold = page.locator("[data-dock-minimize]").first
    fold.dispatch_event("click")
    page.locator('[data-dock-minimize][aria-expanded="false"]').first.wait_for(
        state="attached", timeout=15_000
    )
    steps.mark("fold_panel")
    try:
        _look_at_the_scene(page, viewer, renderer, render_s)
        steps.mark("scene_screenshot")
    finally:  # unfold: the other tests share this page
        fold.dispatch_event("click")
        page.locator('[data-dock-minimize][aria-expanded="true"]').first.wait_for(
            state="attached", timeout=15_000
        )
        steps.mark("unfold_panel")


class _Steps:
    """Records the seconds each step took into ``timings`` (``step_<name>``)."""

    def __init__(self, timings: dict[str, float]) -> None:
        self._timings = timings
        self._t = time.monotonic()

    def mark(self, name: str) -> float:
        now = time.monotonic()
        self._timings[f"step_{name}"] = elapsed = now - self._t
        self._t = now
        return elapsed


def _look_at_the_scene(page, viewer: LoadedViewer, renderer: str, render_s: float) -> None:
    page.wait_for_timeout(400)  # the fold's CSS transition (250 ms)
    png = page.screenshot(path=str(ARTIFACTS_DIR / "viewer_scene.png"))
    boxes = page.evaluate(
        """() => [...document.querySelectorAll(
            '[data-testid=floating-panel], .mantine-Notification-root')].map((e) => {
            const r = e.getBoundingClientRect();
            return {x: r.x, y: r.y, width: r.width, height: r.height}; })"""
    )
    fraction = _solid_fraction(png, boxes)
    viewer.timings_s["solid_fraction"] = fraction
    # Measured at the idle camera (the whole UR5 in view, shadows off): see solid_fraction in
    # viewer_metrics.json; the robot behind the unfolded panel ~0.3 % (slivers); an empty
    # scene (grid, labels) ~0.
    assert fraction > 0.008, (
        f"only {fraction:.4f} of the view is a solid shape: is the robot drawn? (renderer "
        f"{renderer}, fade-in took {render_s:.1f} s; see {ARTIFACTS_DIR / 'viewer_scene.png'})"
    )


def test_token_url_loads_the_connected_client_and_leaves_the_address_bar(
    viewer: LoadedViewer, live_server: LiveServer
) -> None:
    page = viewer.page
    assert viewer.first_response_status == 303  # ?token= -> cookie + redirect
    assert "token" not in page.url and live_server.token not in page.url
    assert live_server.token not in page.evaluate("location.href")
    assert page.url.startswith(f"{live_server.url}/viewer/")

    # The client's websocket goes through the proxy and carries Viser's messages.
    assert [ws.url for ws in viewer.websockets] == [live_server.viewer_ws_url]
    assert not viewer.websockets[0].is_closed()
    assert viewer.frames_received > 0

    # The token lives in an HttpOnly, SameSite=Strict cookie scoped to the viewer.
    cookies = {c["name"]: c for c in page.context.cookies()}
    assert cookies[COOKIE]["httpOnly"] is True
    assert cookies[COOKIE]["sameSite"] == "Strict"
    assert cookies[COOKIE]["path"] == "/viewer"
    assert COOKIE not in page.evaluate("document.cookie")

    # Viser's GUI is there: the panel, and the scene tree knows our nodes.
    assert page.locator("[data-testid=floating-panel]").is_visible()
    assert page.locator('[data-scene-node="/ppsr"]').count() == 1
    assert read_workphase(page) == "idle"  # the session's state reached the browser


def test_the_share_button_is_not_in_the_dom(viewer: LoadedViewer) -> None:
    # Positive control for the icon selector: test_gui_helpers finds it on a plain Viser.
    found = viewer.page.evaluate(
        """() => ({icons: document.querySelectorAll('svg.tabler-icon-share').length,
                   tunnel: document.body.innerHTML.includes('share.viser.studio')})"""
    )
    assert found == {"icons": 0, "tunnel": False}


def test_without_the_token_no_viser_client_is_served(new_context, live_server: LiveServer) -> None:
    context = new_context()
    page = context.new_page()
    sockets: list[str] = []
    page.on("websocket", lambda ws: sockets.append(ws.url))

    response = page.goto(f"{live_server.url}/viewer/")
    assert response is not None and response.status == 401
    assert page.get_by_role("heading", name="Access token required").is_visible()
    assert page.locator("canvas").count() == 0
    assert "Viser" not in page.content()

    response = page.goto(f"{live_server.url}/viewer/?token=not-the-token")
    assert response is not None and response.status == 401
    assert context.cookies() == []

    # Nor does the websocket answer this origin without the cookie.
    result = page.evaluate(OPEN_WEBSOCKET_JS, [live_server.viewer_ws_url, PROTOCOL])
    assert result["opened"] is False and result["messages"] == 0, result
    assert sockets == [live_server.viewer_ws_url]  # only the one this test opened


def test_a_foreign_origin_page_cannot_open_the_viewer_websocket(
    new_context, live_server: LiveServer, foreign_origin: str
) -> None:
    context = new_context()
    # The browser holds a valid viewer cookie (as after a real visit).
    answer = context.request.get(
        f"{live_server.url}/viewer/?token={live_server.token}", max_redirects=0
    )
    assert answer.status == 303
    assert COOKIE in {c["name"] for c in context.cookies()}

    def attempt(page_url: str) -> tuple[dict, list[dict], list[str]]:
        page = context.new_page()
        cdp = context.new_cdp_session(page)
        cdp.send("Network.enable")
        handshakes: list[dict] = []
        errors: list[str] = []
        cdp.on(
            "Network.webSocketWillSendHandshakeRequest",
            lambda e: handshakes.append(e["request"]["headers"]),
        )
        cdp.on("Network.webSocketFrameError", lambda e: errors.append(e["errorMessage"]))
        page.goto(page_url)
        result = page.evaluate(OPEN_WEBSOCKET_JS, [live_server.viewer_ws_url, PROTOCOL])
        page.close()
        return result, handshakes, errors

    # Control: the same script from the viewer's own origin connects and gets Viser's data.
    own, _, _ = attempt(f"{live_server.url}/api/v1/health")
    assert own["opened"] is True and own["messages"] >= 1, own

    foreign, handshakes, errors = attempt(f"{foreign_origin}/evil.html")
    assert foreign["opened"] is False and foreign["messages"] == 0, foreign
    assert [h.get("Origin") for h in handshakes] == [foreign_origin]
    assert any("403" in e for e in errors), errors
    # The proxy refused it for its Origin (Chromium 156 also leaves the cookie off this
    # cross-port handshake, so the Origin check is what the server log shows).
    deadline = time.monotonic() + 3.0
    pattern = re.compile(r"refused websocket from origin '" + re.escape(foreign_origin) + "'")
    while not pattern.search(live_server.log_text()):
        assert time.monotonic() < deadline, (
            f"no Origin refusal logged for {foreign_origin}:\n{live_server.log_text()[-2000:]}"
        )
        time.sleep(0.05)
