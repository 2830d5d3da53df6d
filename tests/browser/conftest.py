"""Real-browser fixtures: Debian's Chromium driven by Playwright against the real server.

* ``browser`` (session): Chromium from ``/usr/bin/chromium`` (``PPSR_CHROMIUM`` overrides),
  launched through Playwright's Python API with :data:`CHROMIUM_ARGS` -- never the browsers
  ``playwright install`` downloads. Tests marked ``browser`` are skipped when Chromium or the
  ``playwright`` package is missing, and FAIL instead when ``CI=true`` (CI must run them;
  ``.ci/run`` installs the ``chromium`` package).
* ``live_server`` (session): the real ``ppsr serve --port 0`` process with ``PPSR_TOKEN`` set
  and a fresh data dir, healthy (``/api/v1/health``) before tests start, stopped at the end
  (SIGTERM, then SIGKILL; bounded); its output goes to a log file (:meth:`LiveServer.log_text`).
* ``new_context``: a factory of fresh browser contexts (no cookies, own storage), all closed at
  the end of the test.
* ``foreign_origin``: a tiny page served by ``http.server`` on another loopback port.
* :func:`open_viewer`: load ``/viewer/?token=...`` and wait until Viser's client is connected
  and has the scene.
* GUI helpers for Viser's Mantine controls, found by their visible label:
  :func:`gui_button`, :func:`click_gui_button`, :func:`gui_input`, :func:`read_gui_text`,
  :func:`wait_for_gui_text`, :func:`open_gui_folder`, :func:`read_workphase`.

DOM of the Viser 1.1.1 client (read from a live page; the selectors the helpers use):

* control panel: ``[data-testid=floating-panel]``; websocket connected: the header icon
  ``svg.tabler-icon-cloud-check``; share button (absent when hidden): ``svg.tabler-icon-share``;
* 3D view: ``canvas[data-engine^="three.js"]``; its ``style.opacity`` rises from 0.05 to 1 once
  the environment map is loaded and the scene drawn (five frames of fade-in);
* scene tree rows: ``[data-scene-node="/ppsr"]`` (in the DOM, but shown only in the
  "Configuration & diagnostics" view once a GUI is defined);
* button: ``button.mantine-Button-root`` whose ``.mantine-Button-label`` is the label (found by
  role and accessible name); a disabled button carries ``disabled``;
* labelled input (text, number, slider, dropdown, checkbox): a row
  ``div.mantine-Flex-root`` holding ``div > p > label`` with the label text, then the
  Mantine input (``input.mantine-Input-input``; the slider's number box; ``input[type=checkbox]``).
  The label's ``for`` does not always match the input's ``id`` (text inputs), so the helpers go
  through the row, not ``get_by_label``;
* folder: ``div.mantine-Paper-root[data-with-border]`` whose first child holds the title; its
  contents are ``aria-hidden="true"`` while collapsed;
* the dashboard's workphase badge: ``[data-workphase]`` (its value, e.g. ``idle``); labels
  may contain ``<wbr>`` (``arm_<wbr>ilc_<wbr>kp``): matched on text content, "arm_ilc_kp";
* folding the panel: ``[data-dock-minimize]`` (``aria-label`` "Minimize panel" / "Expand
  panel", ``aria-expanded`` true / false);
* notifications: ``.mantine-Notification-root`` (``#webgl-software-rendering`` under SwiftShader).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from tests.loopback_http import served

if TYPE_CHECKING:
    from playwright.sync_api import Browser, BrowserContext, Locator, Page, WebSocket

REPO = Path(__file__).resolve().parents[2]
ARTIFACTS_DIR = REPO / "tests" / "artifacts"
TOKEN = "browser-e2e-token-0123456789"
#: Longest wait for a started ``ppsr serve`` to answer its health check [s]: with ``--demo``
#: the lifespan builds two plans (one from the CT phantom) on a machine the suite keeps busy.
START_TIMEOUT_S = 90.0

#: Flags for Debian's Chromium, headless, as root in a container. The first seven keep it
#: offline and quiet (no sandbox: root; no QUIC, sync, component updates, background
#: networking); the last two give WebGL through ANGLE on SwiftShader (software Vulkan):
#: three.js then reports "ANGLE (Google, Vulkan 1.3.0 (SwiftShader Device (Subzero)))".
CHROMIUM_ARGS: tuple[str, ...] = (
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
)
#: Small: software GL's cost grows with the pixel count.
VIEWPORT = {"width": 800, "height": 500}
DEFAULT_TIMEOUT_MS = 15_000

_SCRIPT = Path(sys.executable).parent / "ppsr"
PPSR = (
    [str(_SCRIPT)]
    if _SCRIPT.is_file()
    else [sys.executable, "-c", "import sys; from ppsr_cli import main; sys.exit(main())"]
)


# --- Chromium: find it, or skip (locally) / fail (CI) ------------------------------------------


def chromium_path() -> str | None:
    """Path of Debian's Chromium (``PPSR_CHROMIUM`` overrides), or None when missing."""
    override = os.environ.get("PPSR_CHROMIUM")
    if override:
        return override if os.access(override, os.X_OK) else None
    for candidate in (shutil.which("chromium"), "/usr/bin/chromium"):
        if candidate and os.access(candidate, os.X_OK):
            return candidate
    return None


def _unavailable(reason: str) -> None:
    if os.environ.get("CI") == "true":
        pytest.fail(f"{reason}; CI must run the browser tests (.ci/run installs chromium)")
    pytest.skip(reason)


def require_chromium() -> str:
    """Chromium's path; skips the test when it (or playwright) is missing, fails under CI."""
    path = chromium_path()
    if path is None:
        _unavailable("Chromium not found (apt-get install chromium)")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        _unavailable("the playwright package is missing (pip install -e '.[test]')")
    return path  # type: ignore[return-value]


@pytest.fixture(autouse=True)
def _browser_gate(request: pytest.FixtureRequest) -> None:
    if request.node.get_closest_marker("browser") is not None:
        require_chromium()


@pytest.fixture(scope="package")
def browser() -> Iterator[Browser]:
    path = require_chromium()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        launched = pw.chromium.launch(
            executable_path=path, args=list(CHROMIUM_ARGS), headless=True, timeout=30_000
        )
        renice_browser()  # every page's renderer starts in the group reniced here
        try:
            yield launched
        finally:
            launched.close()


@pytest.fixture
def new_context(browser: Browser) -> Iterator[Callable[..., BrowserContext]]:
    """``new_context(**kwargs)``: a fresh context (own cookies), closed after the test."""
    made: list[BrowserContext] = []

    def make(**kwargs: Any) -> BrowserContext:
        kwargs.setdefault("viewport", VIEWPORT)
        context = browser.new_context(**kwargs)
        context.set_default_timeout(DEFAULT_TIMEOUT_MS)
        made.append(context)
        return context

    yield make
    for context in made:
        with contextlib.suppress(Exception):
            context.close()


# --- the server process ------------------------------------------------------------------------


@dataclass
class LiveServer:
    """A running server process; ``url`` is ``http://127.0.0.1:<port>``."""

    url: str
    token: str
    proc: subprocess.Popen
    log_path: Path

    @property
    def host(self) -> str:
        """``127.0.0.1:<port>``."""
        return self.url.removeprefix("http://")

    @property
    def viewer_ws_url(self) -> str:
        """The websocket the Viser client opens through the proxy."""
        return f"ws://{self.host}/viewer"

    def log_text(self) -> str:
        """Everything the process printed so far (stdout and stderr)."""
        return self.log_path.read_text(errors="replace")

    def get(self, path: str) -> tuple[int, str]:
        """GET ``path`` without credentials and without following redirects."""
        opener = urllib.request.build_opener(_NoRedirect, urllib.request.ProxyHandler({}))
        try:
            with opener.open(self.url + path, timeout=10) as resp:
                return resp.status, resp.read().decode(errors="replace")
        except urllib.error.HTTPError as exc:
            return exc.code, exc.read().decode(errors="replace")

    def stop(self, timeout_s: float = 5.0) -> None:
        """SIGTERM, then SIGKILL after ``timeout_s``; waits at most twice that."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=timeout_s)


def renice_browser(niceness: int = 10) -> int:
    """Lower the priority of this test's own Chromium processes (descendants of this
    process): software GL takes a core, and on a shared 2-core machine it competes with the
    server whose heartbeat the controller watches. Returns how many were reniced.

    Playwright starts Chromium in a session of its own; with Linux's autogroup scheduling on,
    the CPU is shared between sessions first, so a thread's niceness alone did not lower its
    share (the server stalled 100-480 ms, past the controller's 200 ms dead-man): the session
    group is reniced too (``/proc/<pid>/autogroup``), which covers renderers started later."""
    parents: dict[int, int] = {}
    names: dict[int, str] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        name = stat[stat.index("(") + 1 : stat.rindex(")")]
        ppid = int(stat[stat.rindex(")") + 2 :].split()[1])
        parents[int(entry)], names[int(entry)] = ppid, name
    me, done = os.getpid(), 0
    for pid, name in names.items():
        ancestor = parents.get(pid)
        while ancestor not in (None, 0, 1, me):
            ancestor = parents.get(ancestor)
        if ancestor == me and "chrom" in name.lower():
            with contextlib.suppress(OSError):
                Path(f"/proc/{pid}/autogroup").write_text(f"{niceness}\n")
            with contextlib.suppress(OSError):
                for tid in os.listdir(f"/proc/{pid}/task"):  # Linux: niceness is per thread
                    os.setpriority(os.PRIO_PROCESS, int(tid), niceness)
                done += 1
    return done


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    def redirect_request(self, *args: Any, **kwargs: Any) -> None:
        return None


def _start(argv: list[str], log_path: Path) -> LiveServer:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PPSR_")}
    if "PPSR_ASSETS_DIR" in os.environ:
        env["PPSR_ASSETS_DIR"] = os.environ["PPSR_ASSETS_DIR"]
    env["PPSR_TOKEN"] = TOKEN
    env["PYTHONUNBUFFERED"] = "1"
    with log_path.open("wb") as log:
        proc = subprocess.Popen(
            argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env, cwd=REPO
        )
    server = LiveServer("", TOKEN, proc, log_path)
    deadline = time.monotonic() + START_TIMEOUT_S
    try:
        while not server.url:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"ppsr serve did not start:\n{server.log_text()[-3000:]}")
            if m := re.search(r"API docs at (http://127\.0\.0\.1:\d+)/docs", server.log_text()):
                server.url = m.group(1)
            else:
                time.sleep(0.05)
        while True:
            try:
                status, body = server.get("/api/v1/health")
                if status == 200 and json.loads(body).get("store_ok") is True:
                    return server
            except OSError:  # refused, or (URLError, TimeoutError) not answered yet: the
                pass  # port is bound before the lifespan (the --demo plans) has finished
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"ppsr serve never became healthy:\n{server.log_text()[-3000:]}")
            time.sleep(0.05)
    except BaseException:
        server.stop()
        raise


@pytest.fixture(scope="package")
def live_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    """The real ``ppsr serve --port 0`` on a fresh data dir, healthy, stopped at the end."""
    root = tmp_path_factory.mktemp("browser-serve")
    argv = [*PPSR, "serve", "--port", "0", "--data-dir", str(root / "data")]
    server = _start([*argv, "--log-level", "warning"], root / "serve.log")
    try:
        yield server
    finally:
        server.stop()


# --- a page on a foreign origin ----------------------------------------------------------------

_FOREIGN_PAGE = b"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>foreign origin</title></head>
<body><p>A page on another origin.</p></body></html>
"""


class _ForeignHandler(BaseHTTPRequestHandler):
    def do_GET(self) -> None:  # noqa: N802 (http.server's name)
        self.send_response(200)
        self.send_header("Content-Type", "text/html; charset=utf-8")
        self.send_header("Content-Length", str(len(_FOREIGN_PAGE)))
        self.end_headers()
        self.wfile.write(_FOREIGN_PAGE)

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002
        return


@pytest.fixture(scope="package")
def foreign_origin() -> Iterator[str]:
    """``http://127.0.0.1:<other port>``: serves a tiny HTML page at every path."""
    with served(_ForeignHandler) as url:
        yield url


#: ``page.evaluate(OPEN_WEBSOCKET_JS, [url, subprotocol])`` opens a websocket from the page's
#: origin and resolves to ``{opened, messages, code}`` after the first message or the close
#: (``code: "timeout"`` after 8 s).
OPEN_WEBSOCKET_JS = """([url, protocol]) => new Promise((resolve) => {
  const out = {opened: false, messages: 0, code: null};
  const ws = new WebSocket(url, [protocol]);
  ws.binaryType = "arraybuffer";
  ws.onopen = () => { out.opened = true; };
  ws.onmessage = () => { out.messages += 1; if (out.messages === 1) ws.close(1000); };
  ws.onclose = (event) => { out.code = event.code; resolve(out); };
  setTimeout(() => { out.code = "timeout"; resolve(out); }, 8000);
})"""


# --- loading the viewer ------------------------------------------------------------------------


@dataclass
class LoadedViewer:
    """A page with the Viser client loaded and connected."""

    page: Page
    first_response_status: int  # of the ?token= request (the redirect)
    websockets: list[WebSocket] = field(default_factory=list)
    frames_received: int = 0
    console: list[str] = field(default_factory=list)
    timings_s: dict[str, float] = field(default_factory=dict)


def open_viewer(
    context: BrowserContext, server: LiveServer, *, timeout_s: float = 30.0
) -> LoadedViewer:
    """Open ``/viewer/?token=...`` in a new page; wait for the connected client and the scene.

    Records the page's websockets and how many frames they received, its console messages,
    and the time to each stage (``goto``, ``connected``, ``scene``; seconds from the start).
    """
    page = context.new_page()
    timeout_ms = timeout_s * 1e3
    t0 = time.monotonic()
    loaded = LoadedViewer(page=page, first_response_status=0)

    def on_websocket(ws: WebSocket) -> None:
        loaded.websockets.append(ws)

        def count(_: Any) -> None:
            loaded.frames_received += 1

        ws.on("framereceived", count)

    page.on("websocket", on_websocket)
    page.on("console", lambda message: loaded.console.append(message.text))
    response = page.goto(f"{server.url}/viewer/?token={server.token}", timeout=timeout_ms)
    if response is None:
        raise AssertionError("no response for the viewer URL")
    first = response.request
    while first.redirected_from is not None:
        first = first.redirected_from
    first_response = first.response()
    loaded.first_response_status = first_response.status if first_response else 0
    loaded.timings_s["goto"] = time.monotonic() - t0
    page.locator("svg.tabler-icon-cloud-check").wait_for(state="visible", timeout=timeout_ms)
    loaded.timings_s["connected"] = time.monotonic() - t0
    # The scene tree sits in the (hidden) settings view once the dashboard's GUI is shown.
    page.locator('[data-scene-node="/ppsr"]').wait_for(state="attached", timeout=timeout_ms)
    loaded.timings_s["scene"] = time.monotonic() - t0
    return loaded


def wait_for_render(page: Page, *, timeout_s: float = 60.0) -> None:
    """Wait until Viser's canvas has faded in (environment map loaded, scene drawn)."""
    page.wait_for_function(
        "() => { const c = document.querySelector('canvas[data-engine^=\"three.js\"]');"
        " return c !== null && c.style.opacity === '1'; }",
        timeout=timeout_s * 1e3,
        polling=250,
    )


# --- GUI helpers (Viser's Mantine controls, found by visible label) ----------------------------


def _exact(text: str) -> re.Pattern[str]:
    return re.compile(rf"^\s*{re.escape(text)}\s*$")


def gui_button(page: Page, label: str) -> Locator:
    """The visible Viser GUI button(s) whose text is exactly ``label``."""
    return page.get_by_role("button", name=label, exact=True).filter(visible=True)


def click_gui_button(page: Page, label: str, *, timeout_s: float = 10.0) -> None:
    """Click the one visible GUI button labelled ``label`` (waits until it is enabled).

    Raises:
        AssertionError: No such button within ``timeout_s``, or more than one.
        playwright.sync_api.TimeoutError: It stayed disabled for ``timeout_s``.
    """
    button = gui_button(page, label)
    try:
        button.first.wait_for(state="visible", timeout=timeout_s * 1e3)
    except Exception as exc:
        raise AssertionError(f"no visible GUI button {label!r} within {timeout_s} s") from exc
    if (n := button.count()) != 1:
        raise AssertionError(f"{n} visible GUI buttons are labelled {label!r}")
    button.click(timeout=timeout_s * 1e3)


_ROW_XPATH = (
    "xpath=ancestor::div[contains(concat(' ', normalize-space(@class), ' '),"
    " ' mantine-Flex-root ')][1]"
)


def _gui_row(page: Page, label: str) -> Locator:
    return page.locator("label").filter(has_text=_exact(label)).locator(_ROW_XPATH)


def gui_input(page: Page, label: str) -> Locator:
    """The input of the GUI control labelled ``label`` (text, number, slider's number box,
    dropdown, checkbox); present in the DOM even inside a collapsed folder."""
    return _gui_row(page, label).locator("input:not([type=hidden])").first


def read_gui_text(page: Page, label: str, *, timeout_s: float = 10.0) -> str:
    """The current value of the GUI control labelled ``label``, as shown.

    Text/number/dropdown: the input's value; checkbox: ``"true"`` / ``"false"``.

    Raises:
        AssertionError: No control with that label within ``timeout_s``.
    """
    element = gui_input(page, label)
    try:
        element.wait_for(state="attached", timeout=timeout_s * 1e3)
    except Exception as exc:
        raise AssertionError(f"no GUI control labelled {label!r} within {timeout_s} s") from exc
    if element.get_attribute("type") == "checkbox":
        return "true" if element.is_checked() else "false"
    return element.input_value()


def wait_for_gui_text(
    page: Page, label: str, pattern: str | re.Pattern[str], *, timeout_s: float = 10.0
) -> str:
    """Wait until the control labelled ``label`` shows a value matching ``pattern``
    (``re.search``); returns that value.

    Raises:
        AssertionError: It did not within ``timeout_s`` (the message has the last value).
    """
    regex = re.compile(pattern) if isinstance(pattern, str) else pattern
    deadline = time.monotonic() + timeout_s
    value = read_gui_text(page, label, timeout_s=timeout_s)
    while not regex.search(value):
        if time.monotonic() > deadline:
            raise AssertionError(
                f"GUI {label!r} shows {value!r}, not matching {regex.pattern!r}, after "
                f"{timeout_s} s"
            )
        page.wait_for_timeout(50)
        value = read_gui_text(page, label, timeout_s=max(0.1, deadline - time.monotonic()))
    return value


def read_workphase(page: Page, *, timeout_s: float = 10.0) -> str:
    """The dashboard's workphase badge (``[data-workphase]``, an HTML GUI element), e.g. "idle".

    Raises:
        AssertionError: No badge within ``timeout_s``.
    """
    badge = page.locator("[data-workphase]").first
    try:
        badge.wait_for(state="attached", timeout=timeout_s * 1e3)
    except Exception as exc:
        raise AssertionError(f"no workphase badge within {timeout_s} s") from exc
    return badge.get_attribute("data-workphase") or ""


def open_gui_folder(page: Page, title: str, *, timeout_s: float = 10.0) -> None:
    """Expand the GUI folder titled ``title`` if it is collapsed (no-op when open)."""
    folder = page.locator("div.mantine-Paper-root[data-with-border]").filter(
        has=page.locator("xpath=./div[1]").filter(has_text=_exact(title))
    )
    header = folder.first.locator("xpath=./div[1]")
    header.wait_for(state="visible", timeout=timeout_s * 1e3)
    contents = folder.first.locator("xpath=./div[2]")
    if contents.count() and contents.get_attribute("aria-hidden") != "true":
        return
    header.click(timeout=timeout_s * 1e3)
    page.wait_for_function(
        "(el) => el.getAttribute('aria-hidden') !== 'true'",
        arg=contents.element_handle(timeout=timeout_s * 1e3),
        timeout=timeout_s * 1e3,
    )
