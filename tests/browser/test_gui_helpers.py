"""The conftest's GUI helpers in Chromium, against a real Viser GUI behind the real proxy.

A ``ViewerRuntime`` + ``mount_viewer`` app in this process (uvicorn thread) carries a small
GUI whose callbacks change other controls, so each helper is checked end to end: a click
travels browser -> proxy -> Viser callback, the new values travel back and are read by label.
"""

from __future__ import annotations

import contextlib
import io
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import pytest
import uvicorn
import viser
from fastapi import FastAPI

from server.viewer import ViewerRuntime, fixed_token_check, mount_viewer
from tests.polling import wait_for

from .conftest import (
    VIEWPORT,
    click_gui_button,
    gui_button,
    gui_input,
    open_gui_folder,
    read_gui_text,
    wait_for_gui_text,
)

pytestmark = [pytest.mark.browser, pytest.mark.timeout(60)]

TOKEN = "gui-probe-token-0123456789"


@dataclass
class Probe:
    """The probe GUI and what its callbacks saw."""

    url: str
    server: viser.ViserServer
    handles: dict[str, object]
    clicks: list[str] = field(default_factory=list)


def _build_gui(server: viser.ViserServer, probe_clicks: list[str]) -> dict[str, object]:
    gui = server.gui
    with gui.add_folder("Run"):
        start = gui.add_button("Start", color="green", hint="Learn, then puncture")
        abort = gui.add_button("Abort", color="red", disabled=True)
        workphase = gui.add_text("Workphase", "idle", disabled=True)
        live = gui.add_checkbox("Live", True)
        scenario = gui.add_dropdown("Scenario", ("paper", "clinical"), initial_value="paper")
        tip = gui.add_text("Tip → focus [mm]", "–", disabled=True)
    with gui.add_folder("Gains", expand_by_default=False):
        kp = gui.add_number("Kp", 0.7, min=0.0, max=2.0, step=0.01)
    twin_a = gui.add_button("Twin")
    twin_b = gui.add_button("Twin")

    @start.on_click
    def _start(_: object) -> None:
        probe_clicks.append("Start")
        workphase.value = "learning"
        tip.value = "12.50"
        start.disabled = True
        abort.disabled = False

    @abort.on_click
    def _abort(_: object) -> None:
        probe_clicks.append("Abort")
        workphase.value = "aborted"
        abort.disabled = True

    return {
        "start": start,
        "abort": abort,
        "workphase": workphase,
        "live": live,
        "scenario": scenario,
        "kp": kp,
        "twins": (twin_a, twin_b),
    }


@pytest.fixture(scope="module")
def probe() -> Iterator[Probe]:
    runtime = ViewerRuntime(port=0, label="GUI probe").start()
    # Nothing to look at here: skip the environment map so software GL stays idle.
    runtime.server.scene.configure_environment_map(None)
    clicks: list[str] = []
    handles = _build_gui(runtime.server, clicks)
    app = FastAPI()
    mount_viewer(app, runtime, fixed_token_check(TOKEN))
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="off"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    if not wait_for(lambda: server.started, 10.0):
        raise RuntimeError("uvicorn did not start")
    try:
        yield Probe(f"http://127.0.0.1:{port}", runtime.server, handles, clicks)
    finally:
        server.should_exit = True
        thread.join(timeout=10.0)
        sock.close()
        runtime.stop()


@pytest.fixture(scope="module")
def page(browser, probe: Probe):
    context = browser.new_context(viewport=VIEWPORT)
    context.set_default_timeout(15_000)
    page = context.new_page()
    page.goto(f"{probe.url}/viewer/?token={TOKEN}")
    gui_button(page, "Start").first.wait_for(state="visible", timeout=20_000)
    try:
        yield page
    finally:
        context.close()


def test_click_and_read_round_trip_through_the_proxy(page, probe: Probe) -> None:
    assert read_gui_text(page, "Workphase") == "idle"
    assert read_gui_text(page, "Tip → focus [mm]") == "–"
    assert read_gui_text(page, "Live") == "true"
    assert read_gui_text(page, "Scenario") == "paper"
    assert gui_button(page, "Abort").is_disabled()

    click_gui_button(page, "Start")
    assert wait_for_gui_text(page, "Workphase", r"^learning$") == "learning"
    assert probe.clicks == ["Start"]  # the server-side callback ran, once
    assert read_gui_text(page, "Tip → focus [mm]") == "12.50"
    assert gui_button(page, "Start").is_disabled()

    click_gui_button(page, "Abort")  # waits until the server has enabled it
    assert wait_for_gui_text(page, "Workphase", "aborted") == "aborted"
    assert probe.clicks == ["Start", "Abort"]


def test_values_set_by_the_server_are_read_back(page, probe: Probe) -> None:
    probe.handles["workphase"].value = "fault: sensor"
    assert wait_for_gui_text(page, "Workphase", r"^fault") == "fault: sensor"
    probe.handles["live"].value = False
    deadline = time.monotonic() + 5.0
    while read_gui_text(page, "Live") != "false":
        assert time.monotonic() < deadline, "checkbox never showed the server's value"
        page.wait_for_timeout(50)


def test_collapsed_folder_is_read_and_opened(page, probe: Probe) -> None:
    kp = gui_input(page, "Kp")
    assert read_gui_text(page, "Kp") == "0.7"  # readable while the folder is collapsed
    assert not kp.is_visible()
    open_gui_folder(page, "Gains")
    kp.wait_for(state="visible", timeout=5_000)
    open_gui_folder(page, "Gains")  # already open: stays open
    assert kp.is_visible()
    probe.handles["kp"].value = 1.25
    assert wait_for_gui_text(page, "Kp", r"^1\.25$") == "1.25"


def test_helpers_fail_clearly(page) -> None:
    with pytest.raises(AssertionError, match="no visible GUI button 'Launch'"):
        click_gui_button(page, "Launch", timeout_s=0.3)
    with pytest.raises(AssertionError, match="2 visible GUI buttons are labelled 'Twin'"):
        click_gui_button(page, "Twin", timeout_s=2.0)
    with pytest.raises(AssertionError, match="no GUI control labelled 'Kq'"):
        read_gui_text(page, "Kq", timeout_s=0.3)
    with pytest.raises(AssertionError, match="not matching"):
        wait_for_gui_text(page, "Workphase", r"^done$", timeout_s=0.3)
    # A label is matched whole: "Work" does not find "Workphase".
    with pytest.raises(AssertionError):
        read_gui_text(page, "Work", timeout_s=0.3)


def test_share_selector_finds_the_button_of_a_plain_viser(browser) -> None:
    """Positive control for the viewer test's ``svg.tabler-icon-share`` (absent there)."""
    with contextlib.redirect_stdout(io.StringIO()):
        plain = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    plain.scene.configure_environment_map(None)
    context = browser.new_context(viewport=VIEWPORT)
    try:
        page = context.new_page()
        page.goto(f"http://127.0.0.1:{plain.get_port()}/", timeout=15_000)
        page.locator("svg.tabler-icon-cloud-check").wait_for(state="visible", timeout=20_000)
        assert page.locator("svg.tabler-icon-share").count() == 1
    finally:
        context.close()
        with contextlib.redirect_stdout(io.StringIO()):
            plain.stop()
