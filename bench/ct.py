"""CT marker detection: accuracy over random phantoms and speed on a 512 x 512 x 300 series.

Accuracy (issue 11): ``n`` phantoms (``ppsr_core.ct.phantom``), each with its own seed, voxel
(in-plane 0.6-1.0 mm, slices 0.6-2.5 mm), noise (10-40 HU) and a random robot pose (marker M
anywhere the perturbed arm puts it); one scan each (expiration for even seeds, inhalation for
odd). Figures: ball-centre error (every ball) p95 <= 0.1 mm, M2 p95 <= 0.2 mm, and end to end
(CT -> T_robot_ct from the detected balls and the joints -> focus in the robot frame) p95 <=
0.3 mm.

Speed: a phantom written as a 512 x 512 x 300 DICOM series (0.8 x 0.8 x 1.25 mm), then
``read_series`` + ``detect_markers`` timed (median of 3, files in the page cache), target
<= 3 s.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

TARGETS = {"ball_p95_mm": 0.1, "m2_p95_mm": 0.2, "focus_robot_p95_mm": 0.3, "read_detect_s": 3.0}


def _draw(seed: int) -> dict[str, Any]:
    rng = np.random.default_rng([11, seed])
    d = float(rng.uniform(0.6, 1.0))
    return {
        "voxel_mm": (d, d, float(rng.uniform(0.6, 2.5))),
        "noise_hu": float(rng.uniform(10.0, 40.0)),
        "seed": seed,
    }


def accuracy(n: int = 50) -> dict[str, Any]:
    """Detection errors over ``n`` random phantoms."""
    from ppsr_core.ct.detect import detect_markers
    from ppsr_core.ct.phantom import PHASES, make_phantom, render
    from ppsr_core.ct.workflow import balls_in_model_order
    from ppsr_core.robot import default_robot

    robot = default_robot()
    ball_err: list[float] = []
    m2_err: list[float] = []
    focus_err: list[float] = []
    failures: list[dict[str, Any]] = []
    per: list[dict[str, Any]] = []
    for seed in range(n):
        draw = _draw(seed)
        phase = PHASES[seed % 2]
        ph = make_phantom(
            voxel_mm=draw["voxel_mm"], noise_hu=draw["noise_hu"], seed=seed, random_pose=True
        )
        vol = render(ph, phase)
        try:
            det = detect_markers(vol)
        except Exception as exc:  # a failure counts, it is reported, the bench goes on
            failures.append({"seed": seed, "error": str(exc)})
            continue
        ordered, reg = balls_in_model_order(det.balls_ct_m)
        e_b = np.linalg.norm(ordered - ph.balls_ct_m, axis=1) * 1e3
        e_m = float(np.linalg.norm(det.m2_ct_m - ph.m2_ct_m[phase]) * 1e3)
        T = reg.T_robot_ct(robot.T_robot_marker(ph.joint_positions_rad))
        f = ph.focus_ct_m[phase]
        e_f = float(
            np.linalg.norm(
                (T[:3, :3] - ph.T_robot_ct[:3, :3]) @ f + T[:3, 3] - ph.T_robot_ct[:3, 3]
            )
            * 1e3
        )
        ball_err += e_b.tolist()
        m2_err.append(e_m)
        focus_err.append(e_f)
        per.append(
            {
                **draw,
                "phase": phase,
                "ball_max_mm": float(e_b.max()),
                "m2_mm": e_m,
                "focus_robot_mm": e_f,
            }
        )

    def p(a: list[float], q: float) -> float | None:
        return float(np.percentile(a, q)) if a else None

    return {
        "n": n,
        "failures": failures,
        "ball_p50_mm": p(ball_err, 50),
        "ball_p95_mm": p(ball_err, 95),
        "ball_max_mm": p(ball_err, 100),
        "m2_p50_mm": p(m2_err, 50),
        "m2_p95_mm": p(m2_err, 95),
        "m2_max_mm": p(m2_err, 100),
        "focus_robot_p50_mm": p(focus_err, 50),
        "focus_robot_p95_mm": p(focus_err, 95),
        "focus_robot_max_mm": p(focus_err, 100),
        "phantoms": per,
    }


def speed(repeats: int = 3) -> dict[str, Any]:
    """Read + detect time of a 512 x 512 x 300 series."""
    from ppsr_core.ct.detect import detect_markers
    from ppsr_core.ct.dicom import read_series
    from ppsr_core.ct.phantom import make_phantom, render, write_series

    with tempfile.TemporaryDirectory(prefix="ppsr-ct-bench-") as tmp:
        ph = make_phantom(voxel_mm=(0.8, 0.8, 1.25), matrix=(512, 512, 300), seed=1)
        write_series(
            Path(tmp),
            render(ph, "expiration"),
            series_uid="2.25.9001",
            study_uid="2.25.9002",
            frame_uid="2.25.9003",
        )
        times, t_read, t_det = [], [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            vol = read_series(tmp)
            t1 = time.perf_counter()
            det = detect_markers(vol)
            t2 = time.perf_counter()
            times.append(t2 - t0)
            t_read.append(t1 - t0)
            t_det.append(t2 - t1)
        return {
            "shape": list(vol.shape),
            "read_detect_s": float(np.median(times)),
            "read_s": float(np.median(t_read)),
            "detect_s": float(np.median(t_det)),
            "n_objects": len(det.objects),
        }


def run(quick: bool = False) -> dict[str, Any]:
    """Accuracy over 50 phantoms (5 when quick) and the speed figure (1 repeat when quick)."""
    t0 = time.perf_counter()
    out = {
        "accuracy": accuracy(5 if quick else 50),
        "speed": speed(1 if quick else 3),
        "targets": TARGETS,
    }
    out["wall_s"] = time.perf_counter() - t0
    return out


def _f(v: float | None, unit: str) -> str:
    return "n/a" if v is None else f"{v:.3f} {unit}"


def rows(result: dict[str, Any]) -> list[tuple[str, str, str]]:
    """(figure, measured, target) rows."""
    a, s = result["accuracy"], result["speed"]
    n_ok = a["n"] - len(a["failures"])
    return [
        (
            f"CT ball centre error p95 ({n_ok}/{a['n']} phantoms found)",
            _f(a["ball_p95_mm"], "mm"),
            "<= 0.1 mm",
        ),
        ("CT skin marker M2 error p95", _f(a["m2_p95_mm"], "mm"), "<= 0.2 mm"),
        (
            "CT -> robot focus error p95 (end to end)",
            _f(a["focus_robot_p95_mm"], "mm"),
            "<= 0.3 mm",
        ),
        (
            "CT read + detect, 512 x 512 x 300",
            f"{s['read_detect_s']:.2f} s (read {s['read_s']:.2f}, detect {s['detect_s']:.2f})",
            "<= 3 s",
        ),
    ]


if __name__ == "__main__":
    import json
    import sys

    res = run(quick="--quick" in sys.argv)
    for row in rows(res):
        print(" | ".join(row))
    print(json.dumps({k: v for k, v in res["accuracy"].items() if k != "phantoms"}, indent=1))
