"""bench.ct: the accuracy figures on a few phantoms, and the rows."""

from __future__ import annotations

from bench import ct


def test_accuracy_on_two_phantoms_and_rows() -> None:
    acc = ct.accuracy(2)
    assert acc["failures"] == []
    assert len(acc["phantoms"]) == 2
    assert acc["ball_p95_mm"] <= ct.TARGETS["ball_p95_mm"]
    assert acc["m2_p95_mm"] <= ct.TARGETS["m2_p95_mm"]
    assert acc["focus_robot_p95_mm"] <= ct.TARGETS["focus_robot_p95_mm"]
    # The draws cover the ranges.
    for p in acc["phantoms"]:
        assert 0.6 <= p["voxel_mm"][0] <= 1.0 and 0.6 <= p["voxel_mm"][2] <= 2.5
        assert 10.0 <= p["noise_hu"] <= 40.0
    fake_speed = {"read_detect_s": 2.0, "read_s": 0.5, "detect_s": 1.5, "shape": [300, 512, 512]}
    rows = ct.rows({"accuracy": acc, "speed": fake_speed})
    assert len(rows) == 4 and all(len(r) == 3 for r in rows)
    assert rows[3][1].startswith("2.00 s")
