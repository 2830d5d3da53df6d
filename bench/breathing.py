"""Issue 9: the fixed and the adaptive synchronizer side by side on the same patients.

The ``clinical`` plan is built and learned once (20 ILC iterations; phase 1 does not depend on
the synchronizer), then every patient is punctured by both synchronizers, back to back in the
same worker process, so that their wall times are measured side by side:

* ``irregular``: the realistic generator, ``breathing="irregular"``, seeds ``0 .. seeds-1``;
* ``neurokit``: ``traces`` neurokit2 traces (:func:`bench.traces.neurokit_trace`, seeds
  ``0 .. traces-1``) as ``BreathingTrace.from_arrays``; the trace seed also seeds the laser.

Which synchronizer goes first alternates from patient to patient. Per puncture it records the
outcome, the tip-to-focus distance at the end of insertion, the wait from arming, the M2 axis
and tip path errors during insertion, the puncture's wall time and its simulated time; per set
and synchronizer it summarises them (:func:`summarise`) and holds them against :data:`TARGETS`.
The regular-breathing ``paper`` scenario (20 iterations) gives the learning figure and each
synchronizer's regular tip-to-focus.

Workers get the plan and the learning pickled once (~9 MB, < 10 ms to load) and rebuild only
the robot (~4 ms): rebuilding would cost 0.5-1.3 s for the plan and ~4 s for the learning per
worker. The pool forks where it can: measured with 2 workers, a forked pool has run its first
tasks 0.04 s after it starts, a spawned one 7 s after (each child imports the project and loads
the compiled kernels again), and a forked child inherits the kernels the regular runs compiled,
so no puncture pays a compilation in its wall time.

Usage: ``python -m bench.breathing [--seeds 50] [--traces 20] [--workers 2]``.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import pickle
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

SYNCHRONIZERS: tuple[str, str] = ("fixed", "adaptive")
SETS: tuple[str, str] = ("irregular", "neurokit")
#: Seconds from arming within which an insertion must be made.
DONE_WITHIN_S: float = 60.0
#: Duration of a neurokit2 trace [s] (arming to the end of insertion must fit well inside).
TRACE_DURATION_S: float = 180.0

#: Issue 9 section 3: key -> (figure, must reach, goal, direction "<=" or ">=").
TARGETS: dict[str, tuple[str, float, float, str]] = {
    "tip_to_focus_p50_mm": ("tip to focus p50", 1.0, 0.5, "<="),
    "tip_to_focus_p95_mm": ("tip to focus p95", 2.5, 1.0, "<="),
    "done_within_60s": ("insertions done within 60 s of arming", 0.90, 0.98, ">="),
    "m2_axis_error_p95_mm": ("M2 axis error max, p95", 1.0, 0.5, "<="),
    "paper_tip_error_last_mm": ("paper tip error, last iteration", 0.05, 0.05, "<="),
    "wall_ratio": ("wall time of one puncture, adaptive / fixed", 1.3, 1.1, "<="),
}

_STATE: dict[str, Any] = {}


def verdict(key: str, value: float | None) -> str:
    """``"goal"``, ``"must reach"`` or ``"falls short"`` of ``value`` against TARGETS[key]."""
    if value is None or not math.isfinite(value):
        return "falls short"
    _, must, goal, direction = TARGETS[key]

    def ok(limit: float) -> bool:
        return value <= limit if direction == "<=" else value >= limit

    return "goal" if ok(goal) else "must reach" if ok(must) else "falls short"


def _finite(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _init_worker(payload: bytes) -> None:
    """Unpickle the plan and the learning once per worker; the robot is rebuilt (~ms)."""
    from ppsr_core.robot import default_robot

    plan, learning = pickle.loads(payload)
    _STATE.update(plan=plan, learning=learning, robot=default_robot())


def _record(result: Any, sync: str, run_wall_s: float, dt_s: float) -> dict[str, Any]:
    p = result.puncture
    d = p.to_dict()
    sim_s = d.get("sim_s")
    if sim_s is None and d.get("steps") is not None:
        sim_s = d["steps"] * dt_s
    return {
        "synchronizer": sync,
        "reported_synchronizer": d.get("synchronizer"),
        "outcome": d["outcome"],
        "fault_reason": d.get("fault_reason"),
        "tip_to_focus_mm": _finite(d.get("tip_to_focus_mm")),
        "wait_s": _finite(d.get("wait_s")),
        "m2_axis_error_max_mm": _finite(d.get("m2_axis_error_max_mm")),
        "tip_path_error_max_mm": _finite(d.get("tip_path_error_max_mm")),
        "wall_s": float(d["wall_s"]),
        "run_wall_s": run_wall_s,
        "sim_s": _finite(sim_s),
    }


def patient(kind: str, seed: int, fixed_first: bool = True) -> dict[str, Any]:
    """Puncture one patient with both synchronizers (in this process, back to back)."""
    from ppsr_core.control.simulation import simulate

    plan, learning, robot = _STATE["plan"], _STATE["learning"], _STATE["robot"]
    kwargs: dict[str, Any] = {"seed": int(seed)}
    if kind == "irregular":
        kwargs["breathing"] = "irregular"
    elif kind == "neurokit":
        from bench.traces import neurokit_trace
        from ppsr_core.physiology import BreathingTrace

        t_s, displacement_mm = neurokit_trace(int(seed), duration_s=TRACE_DURATION_S)
        kwargs["breathing_trace"] = BreathingTrace.from_arrays(t_s, displacement_mm)
    else:
        raise ValueError(f"unknown patient set {kind!r}")
    order = SYNCHRONIZERS if fixed_first else SYNCHRONIZERS[::-1]
    runs: dict[str, dict[str, Any]] = {}
    for sync in order:
        t0 = time.perf_counter()
        res = simulate(plan, learned=learning, synchronizer=sync, robot=robot, **kwargs)
        runs[sync] = _record(res, sync, time.perf_counter() - t0, float(plan.dt_s))
    return {"set": kind, "seed": int(seed), "first": order[0], "runs": runs}


def _pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def summarise(patients: list[dict[str, Any]]) -> dict[str, Any]:
    """Per synchronizer figures over ``patients`` (all from one set, or all sets)."""
    out: dict[str, Any] = {"patients": len(patients)}
    for sync in SYNCHRONIZERS:
        runs = [p["runs"][sync] for p in patients]
        done = [r for r in runs if r["outcome"] == "done"]
        ttf = [r["tip_to_focus_mm"] for r in done if r["tip_to_focus_mm"] is not None]
        m2 = [r["m2_axis_error_max_mm"] for r in runs if r["m2_axis_error_max_mm"] is not None]
        path = [r["tip_path_error_max_mm"] for r in runs if r["tip_path_error_max_mm"] is not None]
        in_time = [r for r in done if r["wait_s"] is not None and r["wait_s"] <= DONE_WITHIN_S]
        outcomes: dict[str, int] = {}
        for r in runs:
            outcomes[r["outcome"]] = outcomes.get(r["outcome"], 0) + 1
        waits = [r["wait_s"] for r in done if r["wait_s"] is not None]
        out[sync] = {
            "punctures": len(runs),
            "outcomes": outcomes,
            "done": len(done),
            "tip_to_focus_p50_mm": _pct(ttf, 50),
            "tip_to_focus_p95_mm": _pct(ttf, 95),
            "tip_to_focus_max_mm": max(ttf) if ttf else None,
            "done_within_60s": len(in_time) / len(runs) if runs else None,
            "wait_p50_s": _pct(waits, 50),
            "wait_max_s": max(waits) if waits else None,
            "m2_axis_error_p95_mm": _pct(m2, 95),
            "tip_path_error_p95_mm": _pct(path, 95),
            "wall_p50_s": _pct([r["wall_s"] for r in runs], 50),
            "sim_p50_s": _pct([r["sim_s"] for r in runs if r["sim_s"] is not None], 50),
        }
    ratios = [p["runs"]["adaptive"]["wall_s"] / p["runs"]["fixed"]["wall_s"] for p in patients]
    fixed_sum = sum(p["runs"]["fixed"]["wall_s"] for p in patients)
    adaptive_sum = sum(p["runs"]["adaptive"]["wall_s"] for p in patients)
    sim_f = [p["runs"]["fixed"]["sim_s"] for p in patients]
    sim_a = [p["runs"]["adaptive"]["sim_s"] for p in patients]
    per_sim = [
        (p["runs"]["adaptive"]["wall_s"] / a) / (p["runs"]["fixed"]["wall_s"] / f)
        for p, f, a in zip(patients, sim_f, sim_a, strict=True)
        if f and a
    ]
    out["wall_ratio"] = {
        "median_of_ratios": _pct(ratios, 50),
        "ratio_of_sums": adaptive_sum / fixed_sum if fixed_sum > 0 else None,
        "max": max(ratios) if ratios else None,
        # wall per simulated second, adaptive / fixed: the cost of the synchronizer itself,
        # apart from how long each one waits
        "median_per_sim_s": _pct(per_sim, 50),
    }
    return out


def _regular(robot: Any, iterations: int) -> dict[str, Any]:
    """paper and clinical with regular breathing: learning once, then each synchronizer."""
    from ppsr_core.control.simulation import simulate
    from ppsr_core.planning import PlanSpec, build_plan

    out: dict[str, Any] = {}
    for name in ("paper", "clinical"):
        plan = build_plan(PlanSpec.scenario(name), robot)
        first = simulate(plan, iterations=iterations, synchronizer="fixed", robot=robot, seed=0)
        learned = first.learning
        history = learned.history()
        entry: dict[str, Any] = {
            "iterations": len(history),
            "tip_error_max_mm_first": history[0]["tip_error_max_mm"],
            "tip_error_max_mm_last": history[-1]["tip_error_max_mm"],
            "actuator_error_max_mm_last": history[-1]["actuator_error_max_mm"],
            "learning_wall_s": learned.wall_s,
        }
        for sync in SYNCHRONIZERS:
            res = first
            if sync != "fixed":
                res = simulate(plan, learned=learned, synchronizer=sync, robot=robot, seed=0)
            entry[sync] = _record(res, sync, float("nan"), float(plan.dt_s))
            entry[sync].pop("run_wall_s")
        out[name] = entry
        if name == "clinical":
            out["_clinical"] = (plan, learned)
    return out


def run(
    seeds: int = 50,
    traces: int = 20,
    workers: int = 2,
    iterations: int = 20,
    start_method: str | None = None,
) -> dict[str, Any]:
    """Both synchronizers on ``seeds`` irregular and ``traces`` neurokit2 patients.

    Args:
        seeds: Irregular-generator patients (seeds ``0 .. seeds-1``).
        traces: neurokit2 patients (trace seeds ``0 .. traces-1``).
        workers: Worker processes (1: in this process, no pool).
        iterations: ILC iterations of the learning.
        start_method: ``"fork"``, ``"spawn"`` or ``"forkserver"`` for the pool (default fork
            where the platform has it, else spawn).

    Returns:
        ``{"regular": ..., "sets": {set: summary}, "all": summary, "patients": [...],
        "verdicts": {...}, "timing": {...}}`` (JSON-ready, no NaN).
    """
    from ppsr_core.robot import default_robot

    if start_method is None:
        start_method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    t0 = time.perf_counter()
    robot = default_robot()
    regular = _regular(robot, iterations)
    plan, learning = regular.pop("_clinical")
    t_learned = time.perf_counter()
    payload = pickle.dumps((plan, learning), protocol=pickle.HIGHEST_PROTOCOL)
    tasks = [("irregular", s) for s in range(seeds)] + [("neurokit", s) for s in range(traces)]
    firsts = [i % 2 == 0 for i in range(len(tasks))]
    patients: list[dict[str, Any]] = []
    if workers <= 1:
        _init_worker(payload)
        for (kind, seed), first in zip(tasks, firsts, strict=True):
            patients.append(patient(kind, seed, first))
            _progress(patients[-1])
    else:
        ctx = multiprocessing.get_context(start_method)
        with ProcessPoolExecutor(
            workers, mp_context=ctx, initializer=_init_worker, initargs=(payload,)
        ) as pool:
            futures = [
                pool.submit(patient, kind, seed, first)
                for (kind, seed), first in zip(tasks, firsts, strict=True)
            ]
            for fut in futures:
                patients.append(fut.result())
                _progress(patients[-1])
    t_end = time.perf_counter()
    sets = {k: summarise([p for p in patients if p["set"] == k]) for k in SETS}
    every = summarise(patients)
    out = {
        "seeds": seeds,
        "traces": traces,
        "workers": workers,
        "start_method": start_method if workers > 1 else "none",
        "regular": regular,
        "sets": sets,
        "all": every,
        "verdicts": verdicts(sets, every, regular),
        "patients": patients,
        "timing": {
            "learning_s": t_learned - t0,
            "punctures_s": t_end - t_learned,
            "total_s": t_end - t0,
            "payload_bytes": len(payload),
        },
    }
    return _clean(out)


def verdicts(
    sets: dict[str, Any], every: dict[str, Any], regular: dict[str, Any]
) -> dict[str, Any]:
    """Each issue-9 figure, per set and synchronizer, with its verdict against TARGETS."""
    out: dict[str, Any] = {}
    for key in ("tip_to_focus_p50_mm", "tip_to_focus_p95_mm", "done_within_60s"):
        for k in SETS:
            for sync in SYNCHRONIZERS:
                v = sets[k][sync][key]
                out[f"{k}.{sync}.{key}"] = {"value": v, "verdict": verdict(key, v)}
    for sync in SYNCHRONIZERS:
        v = every[sync]["m2_axis_error_p95_mm"]
        out[f"all.{sync}.m2_axis_error_p95_mm"] = {
            "value": v,
            "verdict": verdict("m2_axis_error_p95_mm", v),
        }
    v = regular["paper"]["tip_error_max_mm_last"]
    out["paper.tip_error_max_mm_last"] = {
        "value": v,
        "verdict": verdict("paper_tip_error_last_mm", v),
    }
    v = every["wall_ratio"]["median_of_ratios"]
    out["all.wall_ratio"] = {"value": v, "verdict": verdict("wall_ratio", v)}
    return out


_MARK = {"goal": "meets goal", "must reach": "meets must-reach", "falls short": "FALLS SHORT"}


def _fmt(value: Any, fmt: str) -> str:
    return "n/a" if value is None else fmt.format(value)


def _target(key: str, fmt: str) -> str:
    _, must, goal, direction = TARGETS[key]
    return f"{direction} {fmt.format(must)} (goal {fmt.format(goal)})"


def _worst(*verdicts_: str) -> str:
    order = ("falls short", "must reach", "goal")
    return min(verdicts_, key=order.index)


def rows(res: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    """(figure, fixed, adaptive, target) rows of a :func:`run` result, verdicts inline.

    A section that failed (``{"error": ...}``) gives one row that says so.
    """
    if "error" in res:
        err = "error: " + str(res["error"])[:80]
        return [("issue 9: fixed vs adaptive synchronizer", err, err, "")]
    out: list[tuple[str, str, str, str]] = []
    names = {
        "irregular": f"{res['seeds']} irregular seeds",
        "neurokit": f"{res['traces']} neurokit2 traces",
    }
    for k in SETS:
        sm = res["sets"][k]
        cells = []
        for sync in SYNCHRONIZERS:
            d = sm[sync]
            p50, p95 = d["tip_to_focus_p50_mm"], d["tip_to_focus_p95_mm"]
            v = _worst(verdict("tip_to_focus_p50_mm", p50), verdict("tip_to_focus_p95_mm", p95))
            cells.append(
                f"{_fmt(p50, '{:.2f}')} / {_fmt(p95, '{:.2f}')} mm ({d['done']} done), {_MARK[v]}"
            )
        out.append(
            (
                f"clinical, {names[k]}: tip to focus at end of insertion p50 / p95",
                *cells,
                "<= 1.0 / <= 2.5 mm (goal 0.5 / 1.0)",
            )
        )
    for k in SETS:
        sm = res["sets"][k]
        cells = []
        for sync in SYNCHRONIZERS:
            d = sm[sync]
            v = d["done_within_60s"]
            n_ok = round(v * d["punctures"]) if v is not None else 0
            cells.append(
                f"{_fmt(v and 100 * v, '{:.0f}')} % ({n_ok}/{d['punctures']}), "
                f"{_MARK[verdict('done_within_60s', v)]}"
            )
        out.append(
            (
                f"clinical, {names[k]}: insertions done within 60 s of arming",
                *cells,
                ">= 90 % (goal 98 %)",
            )
        )
    every = res["all"]
    out.append(
        (
            "clinical, all patients: M2 axis error max during insertion, p95",
            *(
                f"{_fmt(every[s]['m2_axis_error_p95_mm'], '{:.2f}')} mm, "
                f"{_MARK[verdict('m2_axis_error_p95_mm', every[s]['m2_axis_error_p95_mm'])]}"
                for s in SYNCHRONIZERS
            ),
            _target("m2_axis_error_p95_mm", "{:.1f} mm"),
        )
    )
    out.append(
        (
            "clinical, all patients: tip path error max during insertion, p95",
            *(_fmt(every[s]["tip_path_error_p95_mm"], "{:.2f} mm") for s in SYNCHRONIZERS),
            "",
        )
    )
    out.append(
        (
            "clinical, all patients: outcomes",
            *(
                ", ".join(f"{o} {n}" for o, n in sorted(every[s]["outcomes"].items()))
                for s in SYNCHRONIZERS
            ),
            "",
        )
    )
    wr = every["wall_ratio"]
    out.append(
        (
            "wall time of one puncture, adaptive / fixed (median of per-patient ratios; "
            "ratio of sums)",
            f"median {_fmt(every['fixed']['wall_p50_s'], '{:.2f}')} s per puncture",
            f"{_fmt(wr['median_of_ratios'], '{:.2f}')}; {_fmt(wr['ratio_of_sums'], '{:.2f}')}, "
            f"{_MARK[verdict('wall_ratio', wr['median_of_ratios'])]}",
            _target("wall_ratio", "{:.1f}"),
        )
    )
    paper = res["regular"]["paper"]
    tip = paper["tip_error_max_mm_last"]
    cell = f"{_fmt(tip, '{:.2e}')} mm, {_MARK[verdict('paper_tip_error_last_mm', tip)]}"
    out.append(
        (
            f"paper, regular breathing, {paper['iterations']} iterations: tip error max, "
            "last iteration (learning does not depend on the synchronizer)",
            cell,
            cell,
            "<= 0.05 mm (goal: no worse than fixed)",
        )
    )
    for name in ("paper", "clinical"):
        reg = res["regular"][name]
        out.append(
            (
                f"{name}, regular breathing: tip to focus at end of insertion",
                *(
                    f"{_fmt(reg[s]['tip_to_focus_mm'], '{:.3g}')} mm ({reg[s]['outcome']})"
                    for s in SYNCHRONIZERS
                ),
                "",
            )
        )
    return out


def _progress(p: dict[str, Any]) -> None:
    f, a = p["runs"]["fixed"], p["runs"]["adaptive"]

    def ttf(r: dict[str, Any]) -> str:
        return f"{r['tip_to_focus_mm']:6.2f}" if r["tip_to_focus_mm"] is not None else "   n/a"

    print(
        f"  {p['set']:9s} {p['seed']:3d}: fixed {f['outcome']:8s} {ttf(f)} mm | "
        f"adaptive {a['outcome']:8s} {ttf(a)} mm wait {a['wait_s']} s",
        file=sys.stderr,
    )


def _clean(x: Any) -> Any:
    """NaN / inf to None, numpy scalars to Python, recursively (for ``allow_nan=False``)."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m bench.breathing", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--traces", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--start-method", default=None, choices=("spawn", "fork", "forkserver"))
    ap.add_argument("--out", default=None, help="write the result JSON here")
    args = ap.parse_args(argv)
    res = run(args.seeds, args.traces, args.workers, start_method=args.start_method)
    text = json.dumps({k: v for k, v in res.items() if k != "patients"}, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w", encoding="utf-8") as fh:
            fh.write(json.dumps(res, indent=1, allow_nan=False) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
