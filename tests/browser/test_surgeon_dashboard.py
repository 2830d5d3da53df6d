"""The dashboard as a surgeon sees it, in real Chromium against a real ``ppsr serve --demo``
(issue 14): screenshots at idle, learning, waiting for the trigger, inserting and holding; the
scene's M2 and focus where the plan puts them at idle (read back from the scene messages the
page received); the Session panel showing a run started through the REST API; the breathing
plot receiving the laser trace.

Runs are started through REST (the other face of the one session), with the paper's fixed
synchronizer: its phases last long enough at x0.5 (waiting ~2 breaths, inserting 6 s of patient
time) for a software-GL screenshot (5-12 s) to show them.

Artifacts in ``tests/artifacts/``: ``surgeon_<workphase>.png`` and ``surgeon_dashboard.json``
(the workphase the badge showed just before and after each picture, the checks' numbers).
Every wait is bounded.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest

from server.viewer.wire import decode_server_frame

from .conftest import (
    ARTIFACTS_DIR,
    LiveServer,
    _start,
    open_viewer,
    renice_browser,
    wait_for_render,
)
from .conftest import PPSR as PPSR_ARGV

pytestmark = [pytest.mark.browser, pytest.mark.timeout(420)]

#: Tall enough for the Status panel and the breathing plot beside the scene.
VIEWPORT = {"width": 1120, "height": 800}
#: Runs stopped by the controller's dead-man on this shared 2-core machine ("server heartbeat
#: lost", the host, not the dashboard) are recorded and run again, this many times at most.
ATTEMPTS = 3
REST_ITERATIONS = 4
REST_SPEED = 0.5
#: The learning run: long enough (~0.05 s per iteration) to be pictured while it learns.
LONG_ITERATIONS = 200
TOLERANCE_M = 1e-3

_WORKPHASE_JS = "() => document.querySelector('[data-workphase]')?.dataset.workphase ?? ''"
#: The shown value of the GUI control labelled ``arg`` (one evaluate: locator round trips
#: wait on animation frames, seconds each under software GL).
_VALUE_JS = (
    "(label) => { const l = [...document.querySelectorAll('label')]"
    ".find((e) => e.textContent.trim() === label);"
    " const row = l?.closest('.mantine-Flex-root');"
    " return row?.querySelector('input:not([type=hidden])')?.value ?? null; }"
)


@pytest.fixture(scope="module")
def demo_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    """``ppsr serve --demo`` of this module's own: the demo plan is stored before the
    dashboard starts, so the idle dashboard previews it."""
    root = tmp_path_factory.mktemp("browser-surgeon")
    argv = [*PPSR_ARGV, "serve", "--port", "0", "--data-dir", str(root / "data"), "--demo"]
    server = _start([*argv, "--log-level", "warning"], root / "serve.log")
    try:
        yield server
    finally:
        server.stop()


class _Frames:
    """Every binary websocket frame the context's pages received (listening from their
    creation, so the scene sent at connection is in), decoded on demand (with arrays)."""

    def __init__(self, context: Any) -> None:
        self.raw: list[bytes] = []
        self._decoded: list[dict[str, Any]] = []
        self._n = 0

        def on_websocket(ws: Any) -> None:
            ws.on("framereceived", self._keep)

        context.on("page", lambda page: page.on("websocket", on_websocket))

    def _keep(self, payload: Any) -> None:
        if isinstance(payload, bytes | bytearray):
            self.raw.append(bytes(payload))

    def messages(self) -> list[dict[str, Any]]:
        for frame in self.raw[self._n :]:
            try:
                self._decoded.extend(decode_server_frame(frame, arrays=True))
            except Exception:
                continue
        self._n = len(self.raw)
        return self._decoded

    def position(self, node: str) -> np.ndarray | None:
        """The last position the page was sent for scene node ``node``."""
        found = None
        for m in self.messages():
            if m.get("name") != node:
                continue
            if m.get("type") == "SetPositionMessage":
                found = m.get("position")
            elif isinstance(m.get("props"), dict) and "position" in m["props"]:
                found = m["props"]["position"]
        return None if found is None else np.asarray(found, dtype=float)

    def plot_updates(self, title: str) -> list[list[np.ndarray]]:
        """The data sent for the uPlot chart titled ``title``, in order."""
        uuid = None
        out = []
        for m in self.messages():
            props = m.get("props") if isinstance(m.get("props"), dict) else m
            if m.get("type") == "GuiUplotMessage" and props.get("title") == title:
                uuid = m.get("uuid")
                out.append(list(props.get("data") or ()))
            elif uuid is not None and m.get("uuid") == uuid and "data" in m.get("updates", {}):
                out.append(list(m["updates"]["data"]))
        return out


def _phase(page: Any) -> str:
    return page.evaluate(_WORKPHASE_JS)


def _wait_phase(
    page: Any,
    wanted: set[str],
    timeout_s: float,
    seen: list[str],
    rest: Any = None,
    *,
    before: str | None = None,
) -> str:
    """Wait for the badge to show one of ``wanted``; a fault (or deferral) fails at once,
    but for ``before``: the badge of the previous run, still shown until the new run's
    first frame."""
    deadline = time.monotonic() + timeout_s
    while True:
        phase = _phase(page)
        if not seen or seen[-1] != phase:
            seen.append(phase)
        if phase in wanted:
            return phase
        stopped = phase in {"fault", "deferred"} - wanted and phase != before
        if phase != before:
            before = None
        if stopped or time.monotonic() > deadline:
            why = "" if rest is None else rest.get("/supervision").json().get("reason")
            raise AssertionError(
                f"no workphase in {sorted(wanted)} within {timeout_s} s: {seen} ({why})"
            )
        page.wait_for_timeout(40)


#: Close Viser's "Software WebGL rendering detected" notice (it covers the scene's corner).
_CLOSE_GL_NOTICE_JS = (
    "() => { for (const n of document.querySelectorAll('.mantine-Notification-root')) {"
    " if (n.textContent.includes('Software WebGL')) n.querySelector('button')?.click(); } }"
)


def _preset(page: Any, label: str) -> None:
    """Click a camera preset button (a DOM click: no wait on software-GL frames)."""
    page.evaluate(
        "(label) => [...document.querySelectorAll('button')]"
        ".find((b) => b.textContent.trim() === label)?.click()",
        label,
    )
    page.wait_for_timeout(800)


def _shoot(page: Any, name: str, record: dict[str, Any]) -> None:
    ARTIFACTS_DIR.mkdir(parents=True, exist_ok=True)
    page.evaluate(_CLOSE_GL_NOTICE_JS)
    before = _phase(page)
    t0 = time.monotonic()
    page.screenshot(path=str(ARTIFACTS_DIR / f"surgeon_{name}.png"), timeout=30_000)
    record[name] = {
        "badge_before": before,
        "badge_after": _phase(page),
        "seconds": round(time.monotonic() - t0, 2),
    }


def _wait_value(page: Any, label: str, wanted: str, timeout_s: float = 15.0) -> str:
    deadline = time.monotonic() + timeout_s
    while (value := page.evaluate(_VALUE_JS, label)) != wanted:
        assert time.monotonic() < deadline, f"{label!r} shows {value!r}, not {wanted!r}"
        page.wait_for_timeout(50)
    return value


class _HeartbeatLost(AssertionError):
    """The run faulted because the controller missed the server's heartbeat."""


def _rest_run(
    page: Any, rest: Any, plan_id: str, seen: list[str], record: dict, shots: dict
) -> None:
    before = _phase(page)
    answer = rest.post(
        "/supervision/start",
        json={
            "plan_id": plan_id,
            "iterations": REST_ITERATIONS,
            "speed": REST_SPEED,
            "synchronizer": "fixed",
            "breathing": "regular",
            "seed": 7,
        },
    )
    assert answer.status_code in (200, 202), answer.text
    try:
        _wait_phase(page, {"learning", "armed", "waiting_trigger"}, 15.0, seen, rest, before=before)
        record["session_panel"] = {
            label: _wait_value(page, label, wanted)
            for label, wanted in (
                ("Iterations K", str(REST_ITERATIONS)),
                ("Speed ×", str(REST_SPEED)),
                ("Synchronizer", "fixed"),
                ("Seed", "7"),
                ("Breathing", "model: regular"),
            )
        }
        _preset(page, "Overview")
        _wait_phase(page, {"waiting_trigger"}, 30.0, seen, rest)
        page.wait_for_timeout(2500)  # some breathing on the plot
        _shoot(page, "waiting_trigger", shots)
        _wait_phase(page, {"inserting"}, 60.0, seen, rest)
        _preset(page, "Puncture site")
        page.wait_for_timeout(2500)  # the needle some way in
        _shoot(page, "inserting", shots)
        _wait_phase(page, {"holding", "done"}, 60.0, seen, rest)
        _shoot(page, "holding", shots)
        _wait_phase(page, {"done"}, 60.0, seen, rest)
    except AssertionError as exc:
        if "heartbeat lost" in str(exc):
            raise _HeartbeatLost(str(exc)) from exc
        raise


def test_surgeon_dashboard_idle_to_holding(browser, demo_server) -> None:
    record: dict[str, Any] = {"screenshots": {}}
    shots = record["screenshots"]
    context = browser.new_context(viewport=VIEWPORT)
    context.set_default_timeout(30_000)
    rest = httpx.Client(
        base_url=f"{demo_server.url}/api/v1",
        headers={"Authorization": f"Bearer {demo_server.token}"},
        trust_env=False,
        timeout=20.0,
    )
    try:
        plans = rest.get("/plans").json()
        items = plans["items"] if isinstance(plans, dict) else plans
        demo = next(p for p in items if p["name"] == "demo")
        trajectory = rest.get(f"/plans/{demo['id']}/trajectory", params={"stride": 100}).json()
        m2_plan = np.asarray(trajectory["skin_marker"][0], dtype=float)
        focus_plan = np.asarray(trajectory["focus"][0], dtype=float)

        frames = _Frames(context)
        viewer = open_viewer(context, demo_server)
        page = viewer.page
        record["chromium_reniced"] = renice_browser()
        seen: list[str] = []
        assert _wait_phase(page, {"idle"}, 10.0, seen, rest) == "idle"
        wait_for_render(page)
        page.wait_for_timeout(1500)  # the preview's frame and the label placement

        # -- idle: M2 and the focus where the plan puts them (the scene messages received).
        deadline = time.monotonic() + 15.0
        while True:
            m2 = frames.position("/ppsr/patient/skin_marker")
            focus = frames.position("/ppsr/patient/focus")
            ok = (
                m2 is not None
                and focus is not None
                and np.linalg.norm(m2 - m2_plan) <= TOLERANCE_M
                and np.linalg.norm(focus - focus_plan) <= TOLERANCE_M
            )
            if ok or time.monotonic() > deadline:
                break
            page.wait_for_timeout(200)
        assert m2 is not None and focus is not None, "no position of M2 / the focus received"
        record["idle_m2_error_mm"] = 1e3 * float(np.linalg.norm(m2 - m2_plan))
        record["idle_focus_error_mm"] = 1e3 * float(np.linalg.norm(focus - focus_plan))
        assert record["idle_m2_error_mm"] <= 1e3 * TOLERANCE_M, (m2, m2_plan)
        assert record["idle_focus_error_mm"] <= 1e3 * TOLERANCE_M, (focus, focus_plan)
        assert frames.position("/ppsr/patient/body/torso") is not None or any(
            m.get("name") == "/ppsr/patient/body/torso" for m in frames.messages()
        ), "the patient's torso was never sent"
        _shoot(page, "idle", shots)

        # -- learning (a long run through REST), pictured, then aborted. (On this shared
        # 2-core machine the controller's dead-man may stop a run first, "server heartbeat
        # lost", a fault: recorded, and the picture taken again once.)
        for attempt in range(ATTEMPTS):
            before = _phase(page)
            answer = rest.post(
                "/supervision/start",
                json={
                    "plan_id": demo["id"],
                    "iterations": LONG_ITERATIONS,
                    "speed": 1.0,
                    "synchronizer": "fixed",
                },
            )
            assert answer.status_code in (200, 202), answer.text
            _wait_phase(page, {"learning"}, 15.0, seen, rest, before=before)
            _wait_value(page, "Iterations K", str(LONG_ITERATIONS))
            page.wait_for_timeout(1500)  # a few iterations on the convergence plot
            _shoot(page, "learning", shots)
            assert rest.post("/supervision/abort").status_code == 200
            if _wait_phase(page, {"aborted", "fault"}, 30.0, seen, rest) == "aborted":
                break
            record.setdefault("faults", []).append(rest.get("/supervision").json()["reason"])
            if shots["learning"]["badge_after"] == "learning" or attempt == ATTEMPTS - 1:
                break
        assert shots["learning"]["badge_before"] == "learning", shots

        # -- a REST run with 4 iterations at x0.5: the Session panel shows its values.
        for attempt in range(ATTEMPTS):
            try:
                _rest_run(page, rest, demo["id"], seen, record, shots)
                break
            except _HeartbeatLost as lost:  # the machine, not the dashboard: again
                record.setdefault("faults", []).append(str(lost)[-120:])
                assert attempt < ATTEMPTS - 1, record["faults"]

        # -- the breathing plot got the laser trace, the peaks and the insertion.
        updates = frames.plot_updates("Laser signal, last 30 s")
        assert updates, "the breathing plot was never sent"
        t, laser, peaks, trigger, depth, delay, insertion = updates[-1]
        record["plot"] = {
            "updates": len(updates),
            "points": int(len(t)),
            "laser_points": int(np.isfinite(laser).sum()),
            "peaks": int((peaks > 0.5).sum()),  # marks and intervals: 1, else 0 (no NaN
            "trigger_marks": int((trigger > 0.5).sum()),  # reaches uPlot)
            "depth_max_mm": float(np.nanmax(depth)),
            "delay_points": int((delay > 0.5).sum()),
            "insertion_points": int((insertion > 0.5).sum()),
            "nan_values": int(sum(np.isnan(a).sum() for a in (laser, peaks, trigger, delay))),
            "span_s": float(t[-1] - t[0]),
        }
        plot = record["plot"]
        assert plot["updates"] >= 5 and plot["laser_points"] >= 100, plot
        assert plot["peaks"] >= 1 and plot["trigger_marks"] == 1, plot
        assert plot["delay_points"] > 0 and plot["insertion_points"] > 0, plot
        assert plot["depth_max_mm"] > 20.0, plot
        assert plot["nan_values"] == 0 and np.isfinite(depth).all(), plot
        record["seen"] = seen
        assert seen.index("waiting_trigger") < seen.index("inserting") < seen.index("done")
    finally:
        ARTIFACTS_DIR.mkdir(parents=True, exist_ok=True)
        (ARTIFACTS_DIR / "surgeon_dashboard.json").write_text(
            json.dumps(record, indent=2, default=str) + "\n"
        )
        rest.close()
        context.close()
