"""``ppsr plan``: build a two-scan puncture plan and print its summary and feasibility.

Usage::

    ppsr plan --scenario paper --json
    ppsr plan FILE.json [--json] [--cycles N] [--standoff-m X] [--trajectory-stride K]

FILE holds ``scans`` (``expiration`` and ``inhalation``, each with ``focus`` and
``skin_marker`` [x, y, z]), ``units`` ("m" default, or "mm"), and the frame: either
``T_robot_ct`` (4x4, metres), or ``registration`` (an object as ``ppsr register`` takes:
``fiducials_ct``, optional ``fiducials_marker``, ``units``, ``fre_threshold_mm``, ``fle_mm``,
``joint_positions_rad``), or ``"frame": "robot"`` for points already in the robot frame.
Optional: ``breathing`` (``period_s``, ``exponent_n``/``exponent``, ``phase_rad``,
``heartbeat`` (true/false/"human"/"pig"), ``rate_bpm``, ``amplitude_mm``,
``skin_heartbeat_fraction``, ``hysteresis_mm``), ``cycles``, ``standoff_m``, ``control_rate_hz``,
``trigger_delay_s``, ``insertion_cycles``, ``name``. Unknown keys, wrong shapes and non-finite
values are refused (one line on stderr, exit 2).
"""

from __future__ import annotations

import argparse
import math
from typing import Any

import numpy as np

from ppsr_core.cli._io import print_json, read_json_file

TOP_KEYS = {
    "scans",
    "units",
    "frame",
    "T_robot_ct",
    "registration",
    "breathing",
    "cycles",
    "standoff_m",
    "control_rate_hz",
    "trigger_delay_s",
    "insertion_cycles",
    "name",
}
SCAN_KEYS = {"focus", "skin_marker"}
BREATHING_KEYS = {
    "period_s",
    "exponent_n",
    "exponent",
    "phase_rad",
    "heartbeat",
    "rate_bpm",
    "amplitude_mm",
    "skin_heartbeat_fraction",
    "hysteresis_mm",
}
REGISTRATION_KEYS = {
    "fiducials_ct",
    "fiducials_marker",
    "units",
    "fre_threshold_mm",
    "fle_mm",
    "joint_positions_rad",
    "targets_ct",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``plan`` options."""
    parser.add_argument("file", nargs="?", metavar="FILE.json", help="plan request (JSON)")
    parser.add_argument(
        "--scenario", choices=("paper", "clinical"), help="a built-in scenario instead of FILE"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    parser.add_argument("--cycles", type=int, help="number of breathing cycles n (even)")
    parser.add_argument("--standoff-m", type=float, help="guide-to-skin standoff [m]")
    parser.add_argument("--control-rate-hz", type=float, help="control rate [Hz] (1000)")
    parser.add_argument(
        "--trajectory-stride",
        type=int,
        metavar="K",
        help="with --json, add every K-th sample of the trajectories as 'trajectory'",
    )


def _fail(msg: str) -> None:
    from ppsr_core.cli import CLIError

    raise CLIError(msg)


def _check_keys(obj: Any, allowed: set[str], where: str) -> dict[str, Any]:
    if not isinstance(obj, dict):
        _fail(f"{where} must be a JSON object")
    unknown = sorted(set(obj) - allowed)
    if unknown:
        _fail(
            f"unknown key(s) in {where}: {', '.join(unknown)} "
            f"(allowed: {', '.join(sorted(allowed))})"
        )
    return obj


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        _fail(f"{where} must be a number")
    f = float(value)
    if not math.isfinite(f):
        _fail(f"{where} must be finite")
    return f


def _integer(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        _fail(f"{where} must be an integer")
    return int(value)


def _array(value: Any, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError):
        _fail(f"{where} must be an array of numbers with shape {shape}")
    if a.shape != shape:
        _fail(f"{where} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        _fail(f"{where} must be finite")
    return a


def _breathing(obj: Any) -> dict[str, Any]:
    from ppsr_core.physiology import BreathingModel, HeartbeatModel

    b = _check_keys(obj, BREATHING_KEYS, "breathing")
    if "exponent" in b and "exponent_n" in b:
        _fail("breathing: give exponent or exponent_n, not both")
    kw: dict[str, Any] = {}
    if "period_s" in b:
        kw["period_s"] = _number(b["period_s"], "breathing.period_s")
    for key in ("exponent_n", "exponent"):
        if key in b:
            kw["exponent_n"] = _integer(b[key], f"breathing.{key}")
    if "phase_rad" in b:
        kw["phase_rad"] = _number(b["phase_rad"], "breathing.phase_rad")
    out: dict[str, Any] = {"breathing": BreathingModel(**kw)}
    hb = b.get("heartbeat", False)
    hb_kw: dict[str, Any] = {}
    for key in ("rate_bpm", "amplitude_mm"):
        if key in b:
            hb_kw[key] = _number(b[key], f"breathing.{key}")
    if hb is False:
        if hb_kw:
            _fail("breathing: rate_bpm/amplitude_mm need heartbeat on")
        out["heartbeat"] = None
    elif hb is True or hb == "human":
        base = HeartbeatModel.human()
        out["heartbeat"] = HeartbeatModel(
            rate_bpm=hb_kw.get("rate_bpm", base.rate_bpm),
            amplitude_mm=hb_kw.get("amplitude_mm", base.amplitude_mm),
        )
    elif hb == "pig":
        base = HeartbeatModel.pig()
        out["heartbeat"] = HeartbeatModel(
            rate_bpm=hb_kw.get("rate_bpm", base.rate_bpm),
            amplitude_mm=hb_kw.get("amplitude_mm", base.amplitude_mm),
        )
    else:
        _fail('breathing.heartbeat must be true, false, "human" or "pig"')
    for key in ("skin_heartbeat_fraction", "hysteresis_mm"):
        if key in b:
            out[key] = _number(b[key], f"breathing.{key}")
    return out


def _registration(obj: Any) -> tuple[Any, np.ndarray | None]:
    from ppsr_core.registration import DEFAULT_FLE_MM, DEFAULT_FRE_THRESHOLD_MM, register

    r = _check_keys(obj, REGISTRATION_KEYS, "registration")
    if "targets_ct" in r:
        _fail("registration.targets_ct is not used by plan (the TRE is reported at the focus)")
    if "fiducials_ct" not in r:
        _fail("registration.fiducials_ct is required")
    reg = register(
        r["fiducials_ct"],
        r.get("fiducials_marker"),
        units=r.get("units", "m"),
        fre_threshold_mm=r.get("fre_threshold_mm", DEFAULT_FRE_THRESHOLD_MM),
        fle_mm=r.get("fle_mm", DEFAULT_FLE_MM),
    )
    q = None
    if "joint_positions_rad" in r:
        raw = r["joint_positions_rad"]
        n = len(raw) if isinstance(raw, list) else -1
        if n not in (6, 7):
            _fail("registration.joint_positions_rad must be a list of 6 or 7 numbers")
        q = _array(raw, (n,), "registration.joint_positions_rad")
    return reg, q


def spec_from_request(doc: Any) -> Any:
    """Validate a plan request document (the FILE) and build the PlanSpec."""
    from ppsr_core.physiology import MotionPoints
    from ppsr_core.planning import PlanSpec, plan_spec_from_ct

    d = _check_keys(doc, TOP_KEYS, "the request")
    if "scans" not in d:
        _fail("the request needs 'scans' (expiration and inhalation)")
    scans = _check_keys(d["scans"], {"expiration", "inhalation"}, "scans")
    pts: dict[str, np.ndarray] = {}
    for phase in ("expiration", "inhalation"):
        if phase not in scans:
            _fail(f"scans.{phase} is required")
        s = _check_keys(scans[phase], SCAN_KEYS, f"scans.{phase}")
        for key in ("focus", "skin_marker"):
            if key not in s:
                _fail(f"scans.{phase}.{key} is required")
            pts[f"{key}_{phase}"] = _array(s[key], (3,), f"scans.{phase}.{key}")
    points = MotionPoints(**pts)
    units = d.get("units", "m")
    if units not in ("m", "mm"):
        _fail(f"units must be 'm' or 'mm', got {units!r}")

    kw: dict[str, Any] = {}
    if "breathing" in d:
        kw.update(_breathing(d["breathing"]))
    if "cycles" in d:
        kw["cycles"] = _integer(d["cycles"], "cycles")
    for key in ("standoff_m", "control_rate_hz", "trigger_delay_s", "insertion_cycles"):
        if key in d:
            kw[key] = _number(d[key], key)
    if "name" in d:
        if not isinstance(d["name"], str) or not d["name"]:
            _fail("name must be a non-empty string")
        kw["name"] = d["name"]
    else:
        kw["name"] = "request"

    sources = [k for k in ("frame", "T_robot_ct", "registration") if k in d]
    if len(sources) != 1:
        _fail('give exactly one of "frame": "robot", "T_robot_ct" or "registration"')
    if "frame" in d:
        if d["frame"] != "robot":
            _fail(
                f'frame must be "robot" (else give T_robot_ct or registration), got {d["frame"]!r}'
            )
        scale = 1e-3 if units == "mm" else 1.0
        robot_pts = MotionPoints(**{k: v * scale for k, v in pts.items()})
        return PlanSpec(points=robot_pts, **kw)
    if "T_robot_ct" in d:
        T = _array(d["T_robot_ct"], (4, 4), "T_robot_ct")
        return plan_spec_from_ct(points, T_robot_ct=T, units=units, **kw)
    reg, q = _registration(d["registration"])
    return plan_spec_from_ct(points, registration=reg, joint_positions_rad=q, units=units, **kw)


def _print_table(summary: dict[str, Any]) -> None:
    f = summary["feasibility"]
    pts = summary["points_robot_m"]

    def v3(a: list[float]) -> str:
        return "(" + ", ".join(f"{x * 1e3:8.2f}" for x in a) + ") mm"

    lines = [
        f"plan '{summary['scenario']}': {'FEASIBLE' if summary['feasible'] else 'NOT FEASIBLE'}",
        f"  period {summary['period_s']:g} s x {summary['cycles']} cycles = "
        f"{summary['duration_s']:g} s at {summary['control_rate_hz']:g} Hz "
        f"({summary['n_samples']} samples)",
        f"  insertion {summary['insertion_start_s']:g} s -> {summary['insertion_end_s']:g} s, "
        f"standoff {summary['standoff_m'] * 1e3:g} mm",
        "  robot-frame points:",
        f"    skin marker  expiration {v3(pts['skin_marker']['expiration'])}",
        f"                 inhalation {v3(pts['skin_marker']['inhalation'])}",
        f"    focus        expiration {v3(pts['focus']['expiration'])}",
        f"                 inhalation {v3(pts['focus']['inhalation'])}",
        f"  depth |focus - M2|: {summary['depth_range_m'][0] * 1e3:.1f} .. "
        f"{summary['depth_range_m'][1] * 1e3:.1f} mm",
    ]
    if "tre_at_focus_mm" in summary:
        lines.append(f"  predicted TRE at the focus: {summary['tre_at_focus_mm']:.3f} mm")
    lines.append("  feasibility:")
    lines.append("    joint       margin[rad]  peak speed / limit [rad/s]  peak acc [rad/s^2]")
    for j in range(6):
        lines.append(
            f"    q{j + 1}        {f['joint_limit_margin_rad'][j]:10.3f}  "
            f"{f['peak_joint_speed_rad_s'][j]:10.3f} / {f['joint_speed_limit_rad_s'][j]:5.2f}"
            f"         {f['peak_joint_acceleration_rad_s2'][j]:8.3f}"
        )
    lines += [
        f"    carriage    max {f['max_carriage_position_m'] * 1e3:.1f} mm of stroke "
        f"{f['stroke_m'] * 1e3:.0f} mm; peak speed {f['peak_carriage_speed_m_s'] * 1e3:.1f} / "
        f"{f['carriage_speed_limit_m_s'] * 1e3:.0f} mm/s; peak acc "
        f"{f['peak_carriage_acceleration_m_s2']:.3f} m/s^2",
        f"    interpolation error {f['interpolation_error_rad']:.2e} rad "
        f"(IK grid {f['ik_rate_hz']:g} Hz)",
    ]
    checks = [
        k
        for k in (
            "reachable",
            "joint_limits_ok",
            "joint_speed_ok",
            "joint_acceleration_ok",
            "depth_within_stroke",
            "carriage_speed_ok",
            "carriage_acceleration_ok",
            "interpolation_ok",
        )
        if not f[k]
    ]
    if checks:
        lines.append(f"    failed checks: {', '.join(checks)}")
    lines.append(f"  built in {summary['build_wall_s'] * 1e3:.0f} ms")
    print("\n".join(lines))


def run(args: argparse.Namespace) -> int:
    """Build the plan and print it."""
    from ppsr_core.planning import PlanSpec, build_plan

    if (args.file is None) == (args.scenario is None):
        _fail("give either FILE.json or --scenario NAME")
    if args.trajectory_stride is not None and args.trajectory_stride < 1:
        _fail("--trajectory-stride must be >= 1")
    if args.file is not None:
        spec = spec_from_request(read_json_file(args.file))
    else:
        spec = PlanSpec.scenario(args.scenario)
    overrides: dict[str, Any] = {}
    if args.cycles is not None:
        overrides["cycles"] = args.cycles
    if args.standoff_m is not None:
        overrides["standoff_m"] = args.standoff_m
    if args.control_rate_hz is not None:
        overrides["control_rate_hz"] = args.control_rate_hz
    if overrides:
        spec = spec.replace(**overrides)
    plan = build_plan(spec)
    summary = plan.summary()
    if args.json:
        if args.trajectory_stride is not None:
            summary["trajectory"] = plan.trajectory(args.trajectory_stride)
        print_json(summary)
    else:
        _print_table(summary)
    return 0
