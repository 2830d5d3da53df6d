"""End to end against the real ``ppsr serve`` process on a loopback port (viewer on).

register -> plan (from that registration and two CT scans) -> simulate -> poll -> result;
supervision start -> stream frames (counted, rate measured on the client) -> abort mid-
insertion -> needle back at zero depth -> audit entries; graceful stop, restart on the same
data dir -> the registration, the plan, the run and the audit are still there. Bounded: the
whole test takes ~30 s (the timeout mark bounds it).
"""

from __future__ import annotations

import json
import signal
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from supervision_support import clinical_scans_ct
from websockets.sync.client import connect

from bench._serve import ServeProcess
from ppsr_core.control.puncture import ZERO_DEPTH_M
from ppsr_core.marker import MARKER_BALLS_M
from ppsr_core.planning.scenarios import clinical_points

TOKEN = "e2e-supervision-token-0123456789"

pytestmark = pytest.mark.timeout(120)


def serve(data_dir: Path) -> ServeProcess:
    """``ppsr serve --port 0`` (viewer on, the token :data:`TOKEN`), healthy."""
    return ServeProcess(data_dir, TOKEN, start_timeout_s=45)


class StreamReader(threading.Thread):
    """Reads stream frames in the background, stamping each with the client's clock."""

    def __init__(self, url: str) -> None:
        super().__init__(daemon=True)
        self.ws = connect(url, additional_headers={"Authorization": f"Bearer {TOKEN}"})
        self.frames: list[tuple[float, dict]] = []
        self._halt = threading.Event()
        self.start()

    def run(self) -> None:
        while not self._halt.is_set():
            try:
                message = self.ws.recv(timeout=1.0)
            except TimeoutError:
                continue
            except Exception:
                return
            self.frames.append((time.monotonic(), json.loads(message)))

    def wait_for(self, predicate, timeout: float) -> dict:
        deadline = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < deadline:
            frames = self.frames
            for _, frame in frames[seen:]:
                if predicate(frame):
                    return frame
            seen = len(frames)
            time.sleep(0.005)
        raise AssertionError(f"no such frame; last {self.frames[-1:]}")

    def close(self) -> None:
        self._halt.set()
        self.ws.close()
        self.join(timeout=5)


def test_register_plan_simulate_supervise_abort_restart(tmp_path: Path) -> None:
    t_test = time.monotonic()
    data_dir = tmp_path / "data"
    server = serve(data_dir)
    print(f"\nserver up after {time.monotonic() - t_test:.1f} s")
    try:
        assert f"{server.url}/viewer/?token=<token>" in server.viewer_line
        # The viewer is mounted and refuses a visitor without the token.
        with pytest.raises(urllib.error.HTTPError) as refused:
            urllib.request.urlopen(server.url + "/viewer/", timeout=10)
        assert refused.value.code == 401

        # register -> plan -> simulate -> poll -> result
        balls_ct = MARKER_BALLS_M @ Rotation.from_rotvec([0.2, -0.1, 0.7]).as_matrix().T + [
            0.05,
            -0.02,
            0.3,
        ]
        status, reg = server.request(
            "POST", "/api/v1/registrations", {"fiducials_ct": balls_ct.tolist()}
        )
        assert status == 201, reg
        plan_doc = {
            "registration_id": reg["id"],
            "scans": clinical_scans_ct(np.array(reg["T_robot_ct"])),
            "units": "m",
            "cycles": 2,
            "breathing": {"period_s": 4.0, "heartbeat": False},
        }
        status, plan = server.request("POST", "/api/v1/plans", plan_doc)
        assert status == 201, plan
        # The CT scans went through the registration back onto the scenario's robot points.
        robot_pts = plan["summary"]["points_robot_m"]
        np.testing.assert_allclose(
            robot_pts["focus"]["expiration"], clinical_points().focus_expiration, atol=1e-9
        )
        np.testing.assert_allclose(
            robot_pts["skin_marker"]["inhalation"],
            clinical_points().skin_marker_inhalation,
            atol=1e-9,
        )
        status, sim = server.request(
            "POST", f"/api/v1/plans/{plan['id']}/simulations", {"iterations": 2}
        )
        assert status == 202, sim
        # supervision: start -> stream -> abort mid-insertion -> zero depth -> audit
        reader = StreamReader(server.ws_url)
        try:
            status, started = server.request(
                "POST",
                "/api/v1/supervision/start",
                {"plan_id": plan["id"], "iterations": 2, "speed": 20},
            )
            assert status == 202, started
            run_id = started["run_id"]
            reader.wait_for(
                lambda f: (
                    f.get("run_id") == run_id
                    and f["workphase"] == "inserting"
                    and f["depth_m"] > 2e-3
                ),
                timeout=60,
            )
            status, aborted = server.request("POST", "/api/v1/supervision/abort")
            assert status == 200 and aborted["action"] == "retract", aborted
            assert aborted["from"] == "inserting" and aborted["to"] == "retracting"
            final = reader.wait_for(
                lambda f: f.get("run_id") == run_id and f["workphase"] == "aborted", timeout=30
            )
            assert final["depth_m"] < ZERO_DEPTH_M
            time.sleep(1.0)  # idle frames keep coming after the run
        finally:
            reader.close()
        frames = [(t, f) for t, f in reader.frames if f.get("type") == "state"]
        run = [(t, f) for t, f in frames if f["run_id"] == run_id]
        phases = [f["workphase"] for _, f in run]
        order = [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]]
        assert order[0] == "learning" and order[-3:] == ["inserting", "retracting", "aborted"]
        puncture = [t for t, f in run if f["workphase"] in ("waiting_trigger", "inserting")]
        rate_hz = (len(puncture) - 1) / (puncture[-1] - puncture[0])
        idle = [t for t, f in run if f["workphase"] == "aborted"]
        idle_hz = (len(idle) - 1) / (idle[-1] - idle[0]) if len(idle) > 2 else 0.0
        print(
            f"\nstream: {len(frames)} frames, {rate_hz:.1f} Hz during the puncture, "
            f"{idle_hz:.1f} Hz idle; abort ack {aborted['ack_ms']:.1f} ms"
        )
        assert rate_hz >= 30.0
        assert idle_hz >= 20.0

        # The simulation ran in the worker process meanwhile: poll it to its result.
        deadline = time.monotonic() + 60
        while sim["status"] in ("queued", "running"):
            assert time.monotonic() < deadline, sim
            time.sleep(0.1)
            sim = server.get(f"/api/v1/simulations/{sim['id']}")
        assert sim["status"] == "done", sim.get("error")
        print(f"simulation done after {time.monotonic() - t_test:.1f} s")
        assert len(sim["iterations"]) == 2 and sim["final"]["tip_to_focus_mm"] is not None

        state = server.get("/api/v1/supervision")
        assert state["workphase"] == "aborted" and state["depth_m"] < ZERO_DEPTH_M
        audit = server.get("/api/v1/audit?action=supervision&limit=100")["items"]
        seen = {(e["action"], e["before"], e["after"]) for e in audit}
        assert ("supervision.start", "idle", "learning") in seen
        assert ("supervision.abort", "inserting", "retracting") in seen
        assert ("supervision.workphase", "inserting", "retracting") in seen
        assert ("supervision.workphase", "retracting", "aborted") in seen
        assert all(e["actor"] in ("operator", "system") for e in audit)
    finally:
        assert server.stop(), "ppsr serve did not stop within 20 s of SIGTERM"
    # uvicorn shuts down gracefully, then re-raises the SIGTERM it caught (exit code -15).
    assert server.proc.returncode in (0, -signal.SIGTERM), server.proc.returncode
    assert "Traceback" not in server.stderr and "ERROR" not in server.stderr, server.stderr

    print(f"stopped after {time.monotonic() - t_test:.1f} s")
    again = serve(data_dir)
    try:
        assert again.get(f"/api/v1/registrations/{reg['id']}")["fre_mm"] == reg["fre_mm"]
        assert again.get(f"/api/v1/plans/{plan['id']}")["id"] == plan["id"]
        kept = again.get(f"/api/v1/simulations/{sim['id']}")
        assert kept["status"] == "done" and kept["iterations"] == sim["iterations"]
        audit = again.get("/api/v1/audit?action=supervision&limit=100")["items"]
        assert {("supervision.abort", "inserting", "retracting")} <= {
            (e["action"], e["before"], e["after"]) for e in audit
        }
        assert again.get("/api/v1/supervision")["workphase"] == "idle"  # a new process
    finally:
        again.stop()
    assert "Traceback" not in again.stderr, again.stderr
    # Bounded by the timeout mark; measured 27 s on a quiet machine, 57 s at load 8 on 2 cores
    # (most of it is the three Python processes importing pinocchio, scipy and viser).
    print(f"e2e total {time.monotonic() - t_test:.1f} s")
