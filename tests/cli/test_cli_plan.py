"""``ppsr plan``: JSON keys, readable output, request files and exit codes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ppsr_cli import main
from ppsr_core.planning import PlanSpec

PAPER = PlanSpec.scenario("paper").points

#: The ppsr console script, run in a fresh interpreter.
PPSR = [sys.executable, "-c", "import sys; from ppsr_cli import main; sys.exit(main())"]

#: A rigid CT -> robot transform: rotation of 90 deg about z plus a translation [m].
T_ROBOT_CT = np.array(
    [
        [0.0, -1.0, 0.0, 0.40],
        [1.0, 0.0, 0.0, -0.10],
        [0.0, 0.0, 1.0, 0.05],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


def _scans(points, T_ct_robot=None, scale=1.0) -> dict:
    T_ct_robot = np.eye(4) if T_ct_robot is None else T_ct_robot

    def tr(p):
        return ((T_ct_robot[:3, :3] @ p + T_ct_robot[:3, 3]) * scale).tolist()

    return {
        "expiration": {
            "focus": tr(points.focus_expiration),
            "skin_marker": tr(points.skin_marker_expiration),
        },
        "inhalation": {
            "focus": tr(points.focus_inhalation),
            "skin_marker": tr(points.skin_marker_inhalation),
        },
    }


def _write(tmp_path: Path, doc: dict, name: str = "req.json") -> str:
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return str(path)


def _run(capsys, argv):
    code = main(["plan", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_scenario_json(capsys):
    code, out, err = _run(capsys, ["--scenario", "paper", "--json"])
    assert code == 0, err
    s = json.loads(out)
    for key in (
        "points_robot_m",
        "depth_range_m",
        "feasible",
        "feasibility",
        "duration_s",
        "cycles",
        "period_s",
        "control_rate_hz",
        "n_samples",
        "standoff_m",
        "insertion_start_s",
        "scenario",
    ):
        assert key in s
    assert s["scenario"] == "paper" and s["n_samples"] == 8001 and s["insertion_start_s"] == 2.0
    assert set(s["points_robot_m"]) == {"skin_marker", "focus"}
    assert set(s["points_robot_m"]["focus"]) == {"expiration", "inhalation"}
    assert isinstance(s["feasible"], bool)
    assert s["feasible"] == s["feasibility"]["feasible"]


def test_readable_table(capsys):
    code, out, _ = _run(capsys, ["--scenario", "paper", "--control-rate-hz", "200"])
    assert code == 0
    assert "plan 'paper'" in out and "FEASIBLE" in out and "carriage" in out


def test_robot_frame_and_ct_frame_requests_agree(tmp_path, capsys):
    common = {"cycles": 2, "standoff_m": 0.03, "control_rate_hz": 200}
    robot_doc = {"scans": _scans(PAPER), "frame": "robot", **common}
    T_ct_robot = np.linalg.inv(T_ROBOT_CT)
    ct_doc = {
        "scans": _scans(PAPER, T_ct_robot, scale=1e3),
        "units": "mm",
        "T_robot_ct": T_ROBOT_CT.tolist(),
        **common,
    }
    code, out, err = _run(capsys, [_write(tmp_path, robot_doc, "r.json"), "--json"])
    assert code == 0, err
    s_robot = json.loads(out)
    code, out, err = _run(capsys, [_write(tmp_path, ct_doc, "c.json"), "--json"])
    assert code == 0, err
    s_ct = json.loads(out)
    for point in ("skin_marker", "focus"):
        for phase in ("expiration", "inhalation"):
            np.testing.assert_allclose(
                s_ct["points_robot_m"][point][phase],
                s_robot["points_robot_m"][point][phase],
                atol=1e-12,
            )
    assert s_ct["depth_range_m"] == pytest.approx(s_robot["depth_range_m"], abs=1e-12)
    assert s_ct["T_robot_ct"] == T_ROBOT_CT.tolist()
    assert s_ct["points_ct_m"]["focus"]["expiration"] == pytest.approx(
        (T_ct_robot[:3, :3] @ PAPER.focus_expiration + T_ct_robot[:3, 3]).tolist()
    )
    assert "tre_at_focus_mm" not in s_ct


def test_registration_request_with_breathing(tmp_path, capsys):
    from ppsr_core.marker import MARKER_BALLS_M
    from ppsr_core.robot import default_robot

    robot = default_robot()
    q = np.array(robot.q_home, dtype=float)
    T_marker_ct = np.eye(4)
    T_marker_ct[:3, 3] = [0.1, -0.2, 0.3]
    balls_ct = MARKER_BALLS_M - T_marker_ct[:3, 3]
    T_robot_ct = robot.T_robot_marker(q) @ T_marker_ct
    doc = {
        "scans": _scans(PAPER, np.linalg.inv(T_robot_ct)),
        "registration": {"fiducials_ct": balls_ct.tolist(), "joint_positions_rad": q[:6].tolist()},
        "breathing": {"period_s": 4.0, "exponent": 2, "heartbeat": True, "amplitude_mm": 0.5},
        "cycles": 2,
        "control_rate_hz": 200,
        "name": "reg-demo",
    }
    code, out, err = _run(capsys, [_write(tmp_path, doc), "--json", "--trajectory-stride", "50"])
    assert code == 0, err
    s = json.loads(out)
    assert s["scenario"] == "reg-demo" and s["tre_at_focus_mm"] > 0.0
    assert s["heartbeat"]["amplitude_mm"] == 0.5
    np.testing.assert_allclose(
        s["points_robot_m"]["focus"]["inhalation"], [0.2, 0.2, 0.1], atol=1e-9
    )
    assert len(s["trajectory"]["t_s"]) == 33  # 1601 samples, every 50th + the last


@pytest.mark.parametrize(
    "doc, message",
    [
        ({"scans": "x", "frame": "robot"}, "scans must be a JSON object"),
        ({"frame": "robot"}, "needs 'scans'"),
        ({"scans": _scans(PAPER), "frame": "robot", "colour": 1}, "unknown key"),
        ({"scans": _scans(PAPER), "frame": "robot", "breathing": {"bpm": 3}}, "unknown key"),
        ({"scans": _scans(PAPER)}, "exactly one of"),
        ({"scans": _scans(PAPER), "frame": "ct"}, 'frame must be "robot"'),
        ({"scans": _scans(PAPER), "frame": "robot", "T_robot_ct": np.eye(4).tolist()}, "one of"),
        ({"scans": _scans(PAPER), "T_robot_ct": [[1, 0, 0], [0, 1, 0]]}, "shape (4, 4)"),
        ({"scans": _scans(PAPER), "frame": "robot", "cycles": 3}, "cycles must be even"),
        ({"scans": _scans(PAPER), "frame": "robot", "cycles": 2.5}, "cycles must be an integer"),
        ({"scans": _scans(PAPER), "frame": "robot", "standoff_m": 0}, "standoff_m must be > 0"),
        ({"scans": _scans(PAPER), "frame": "robot", "units": "cm"}, "units must be"),
        (
            {"scans": _scans(PAPER), "frame": "robot", "breathing": {"period_s": -1}},
            "period_s",
        ),
        (
            {
                "scans": {
                    "expiration": {"focus": [0, 0], "skin_marker": [0, 0, 0]},
                    "inhalation": {"focus": [0, 0, 0], "skin_marker": [0, 0, 1]},
                },
                "frame": "robot",
            },
            "shape (3,)",
        ),
    ],
)
def test_bad_requests_exit_2(tmp_path, capsys, doc, message):
    code, out, err = _run(capsys, [_write(tmp_path, doc), "--json"])
    assert code == 2
    assert out == ""
    assert err.count("\n") == 1 and message in err, err


def test_nan_in_file_and_missing_file(tmp_path, capsys):
    path = tmp_path / "nan.json"
    path.write_text('{"scans": {}, "frame": "robot", "standoff_m": NaN}')
    code, _, err = _run(capsys, [str(path)])
    assert code == 2 and "non-finite" in err
    # 1e999 parses to inf in Python's json: refused as non-finite
    doc = json.dumps({"scans": _scans(PAPER), "frame": "robot", "standoff_m": 12345.0})
    path.write_text(doc.replace("12345.0", "1e999"))
    code, _, err = _run(capsys, [str(path)])
    assert code == 2 and "standoff_m must be finite" in err
    code, _, err = _run(capsys, [str(tmp_path / "missing.json")])
    assert code == 2 and err.count("\n") == 1


def test_file_xor_scenario(tmp_path, capsys):
    code, _, err = _run(capsys, [])
    assert code == 2 and "FILE.json or --scenario" in err
    doc = {"scans": _scans(PAPER), "frame": "robot"}
    code, _, err = _run(capsys, [_write(tmp_path, doc), "--scenario", "paper"])
    assert code == 2


def test_bad_override_and_unreachable(tmp_path, capsys):
    code, _, err = _run(capsys, ["--scenario", "paper", "--cycles", "3"])
    assert code == 2 and "cycles must be even" in err
    far = PlanSpec.scenario("paper").points
    shifted = {
        k: {kk: [x + 2.0 for x in vv] for kk, vv in v.items()} for k, v in _scans(far).items()
    }
    code, _, err = _run(capsys, [_write(tmp_path, {"scans": shifted, "frame": "robot"})])
    assert code == 2 and "t_plan" in err and err.count("\n") == 1


def test_subprocess_json():
    argv = ["plan", "--scenario", "clinical", "--control-rate-hz", "200", "--json"]
    proc = subprocess.run([*PPSR, *argv], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    s = json.loads(proc.stdout)
    assert s["scenario"] == "clinical" and s["cycles"] == 4 and s["feasible"] is True
    assert s["n_samples"] == 3201


def test_insertion_profile_in_request(tmp_path, capsys):
    doc = {
        "scans": _scans(PAPER),
        "frame": "robot",
        "control_rate_hz": 200,
        "trigger_delay_s": 1.0,
        "insertion_cycles": 1.5,
        "blend_s": 0.1,
        "breathing": {"hysteresis_mm": 2.0},
    }
    code, out, err = _run(capsys, [_write(tmp_path, doc), "--json"])
    assert code == 0, err
    s = json.loads(out)
    assert s["insertion_start_s"] == 1.0 and s["insertion_end_s"] == 7.0
    assert s["delay_samples"] == 200 and s["breathing"]["hysteresis_mm"] == 2.0
