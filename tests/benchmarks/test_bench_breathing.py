"""bench.breathing: the issue-9 section (fixed vs adaptive synchronizer on the same patients)."""

from __future__ import annotations

import json
import math

import pytest

from bench import breathing, report


def _run(sync: str, outcome: str, ttf: float | None, wait: float, wall: float) -> dict:
    return {
        "synchronizer": sync,
        "outcome": outcome,
        "tip_to_focus_mm": ttf,
        "wait_s": wait,
        "m2_axis_error_max_mm": 0.3,
        "tip_path_error_max_mm": 0.4,
        "wall_s": wall,
        "run_wall_s": wall,
        "sim_s": 20.0,
    }


def test_verdicts_against_the_targets():
    assert breathing.verdict("tip_to_focus_p50_mm", 0.4) == "goal"
    assert breathing.verdict("tip_to_focus_p50_mm", 0.9) == "must reach"
    assert breathing.verdict("tip_to_focus_p50_mm", 1.1) == "falls short"
    assert breathing.verdict("done_within_60s", 0.99) == "goal"
    assert breathing.verdict("done_within_60s", 0.9) == "must reach"
    assert breathing.verdict("done_within_60s", 0.5) == "falls short"
    assert breathing.verdict("wall_ratio", None) == "falls short"
    assert breathing.verdict("wall_ratio", math.nan) == "falls short"


def test_summary_counts_done_within_60_s_and_ratios():
    patients = [
        {
            "set": "irregular",
            "seed": 0,
            "runs": {
                "fixed": _run("fixed", "done", 5.0, 10.0, 2.0),
                "adaptive": _run("adaptive", "done", 0.5, 20.0, 2.2),
            },
        },
        {
            "set": "irregular",
            "seed": 1,
            "runs": {
                "fixed": _run("fixed", "done", 7.0, 70.0, 2.0),
                "adaptive": _run("adaptive", "timeout", None, 90.0, 3.0),
            },
        },
    ]
    s = breathing.summarise(patients)
    assert s["fixed"]["done"] == 2 and s["fixed"]["done_within_60s"] == 0.5
    assert s["adaptive"]["outcomes"] == {"done": 1, "timeout": 1}
    assert s["adaptive"]["done_within_60s"] == 0.5
    assert s["adaptive"]["tip_to_focus_p50_mm"] == 0.5
    assert s["wall_ratio"]["median_of_ratios"] == pytest.approx((1.1 + 1.5) / 2)
    assert s["wall_ratio"]["ratio_of_sums"] == pytest.approx(5.2 / 4.0)


def test_failed_section_is_a_row_not_a_crash():
    (row,) = breathing.rows({"error": "TypeError: boom"})
    assert "boom" in row[1] and "boom" in row[2]


@pytest.mark.slow
def test_run_small_structure_and_finite_numbers():
    res = breathing.run(seeds=2, traces=1, workers=1)
    json.dumps(res, allow_nan=False)  # JSON-ready
    assert res["seeds"] == 2 and res["traces"] == 1
    assert len(res["patients"]) == 3
    for p in res["patients"]:
        assert set(p["runs"]) == set(breathing.SYNCHRONIZERS)
        for sync, r in p["runs"].items():
            assert r["synchronizer"] == sync and r["reported_synchronizer"] == sync
            assert r["wall_s"] > 0 and math.isfinite(r["wall_s"])
            if r["outcome"] == "done":
                assert math.isfinite(r["tip_to_focus_mm"]) and r["tip_to_focus_mm"] >= 0
                assert math.isfinite(r["wait_s"]) and r["wait_s"] >= 0
    for k in breathing.SETS:
        sm = res["sets"][k]
        for sync in breathing.SYNCHRONIZERS:
            d = sm[sync]
            assert d["punctures"] == (2 if k == "irregular" else 1)
            assert sum(d["outcomes"].values()) == d["punctures"]
            assert 0.0 <= d["done_within_60s"] <= 1.0
        assert math.isfinite(sm["wall_ratio"]["median_of_ratios"])
    paper = res["regular"]["paper"]
    assert paper["tip_error_max_mm_last"] < 0.05
    assert all(math.isfinite(paper[s]["tip_to_focus_mm"]) for s in breathing.SYNCHRONIZERS)
    assert all(
        v["verdict"] in ("goal", "must reach", "falls short") for v in res["verdicts"].values()
    )
    rows = breathing.rows(res)
    assert all(len(r) == 4 for r in rows) and len(rows) >= 10
    md = report.markdown(
        {
            "paper": {
                "tip_error_max_mm_last": 1e-3,
                "actuator_error_max_mm_last": 1e-4,
                "tip_fall": 100.0,
                "tip_to_focus_mm_regular": 1e-3,
            },
            "speed": {
                "ilc_wall_s": 1.0,
                "bare_wall_s": 1.0,
                "ratio": 1.0,
                "ratio_cpu": 1.0,
                "pin_step_us": 1.0,
                "rtb_step_us": 1.0,
            },
            "breathing": res,
        }
    )
    assert "| figure | fixed | adaptive | target |" in md
