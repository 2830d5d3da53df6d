"""``ppsr simulate`` and ``ppsr bench`` contracts (short runs)."""

from __future__ import annotations

import json
import math

import pytest

from ppsr_core.cli import main
from ppsr_core.cli.simulate import parse_gain_overrides
from ppsr_core.errors import InvalidInputError


def _finite(obj) -> bool:
    if isinstance(obj, dict):
        return all(_finite(v) for v in obj.values())
    if isinstance(obj, list):
        return all(_finite(v) for v in obj)
    if isinstance(obj, float):
        return math.isfinite(obj)
    return True


def test_simulate_json_contract(capsys):
    code = main(["simulate", "--scenario", "paper", "--iterations", "2", "--json", "--quiet"])
    out = capsys.readouterr().out
    assert code == 0
    assert out.count("\n") == 1  # one JSON object, nothing else on stdout
    d = json.loads(out)
    assert _finite(d)
    assert [r["iteration"] for r in d["iterations"]] == [1, 2]
    for r in d["iterations"]:
        assert len(r["joint_error_max_rad"]) == 6
        assert r["actuator_error_max_mm"] >= 0 and r["tip_error_max_mm"] >= 0
    # learning made the second iteration better than the first
    assert d["iterations"][1]["tip_error_max_mm"] < d["iterations"][0]["tip_error_max_mm"]
    f = d["final"]
    assert len(f["joint_positions_rad"]) == 6 and len(f["expected_joint_positions_rad"]) == 6
    assert isinstance(f["actuator_position_m"], float)
    assert f["expected_actuator_position_m"] == pytest.approx(0.1554, abs=1e-3)
    assert f["tip_to_focus_mm"] is not None and f["tip_to_focus_mm"] < 1.0
    assert d["wall_s"] > 0
    assert d["puncture"]["phase"] == "done"


def test_simulate_rejects_unknown_gain_and_bad_values(capsys):
    assert main(["simulate", "--gain", "no_such_gain=1", "--json"]) == 2
    assert "unknown gain" in capsys.readouterr().err
    assert main(["simulate", "--gain", "arm_kp=-5", "--json"]) == 2
    assert main(["simulate", "--gain", "arm_kp", "--json"]) == 2
    assert main(["simulate", "--iterations", "0", "--json"]) == 2


def test_gain_override_parsing():
    assert parse_gain_overrides(["arm_kp=100", "arm_kd=1,2,3,4,5,6"]) == {
        "arm_kp": 100.0,
        "arm_kd": [1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
    }
    with pytest.raises(InvalidInputError):
        parse_gain_overrides(["arm_kp=abc"])
