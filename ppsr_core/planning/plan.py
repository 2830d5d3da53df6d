"""build_plan: desired trajectories of both channels from a PlanSpec.

Arm channel: the guide IK (``PPSRRobot.solve_guide_ik``) is solved warm-started along a coarse
grid (``spec.ik_rate_hz``, 100 Hz by default), so consecutive solutions stay on one branch,
and interpolated to the control rate with a C2 cubic spline (``scipy.interpolate.CubicSpline``)
whose derivatives give qd_d and qdd_d. Without a heartbeat the motion repeats every period T:
one period is solved, the loop is closed (a second pass pulls the redundant roll about the
needle axis back onto the start so q(T) = q(0)) and a periodic spline covers the whole plan.
With a heartbeat (not commensurate with breathing) the whole horizon is solved. The spline is
checked against the IK: the guide residual at every midpoint between knots and direct IK
solves at seeded random instants; if the error exceeds ``MAX_INTERPOLATION_ERROR_RAD`` the grid
is refined (doubled) up to the control rate.

Actuator channel: the carriage position p_d(t) = sigma(tau) (standoff + D(t)) per ``docs/timing.md``
(see ``planning.profile``), with exact derivatives from the analytic physiology.

The needle tip tip_d(t) comes from forward kinematics of q_d and equals
M2 + (p_d - standoff) * axis.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.interpolate import CubicSpline

from ppsr_core.errors import (
    DepthBeyondStrokeError,
    InvalidInputError,
    PlanningError,
    UnreachableError,
)
from ppsr_core.planning.profile import InsertionRamp, carriage_profile, distance_derivatives
from ppsr_core.planning.spec import POINT_FIELDS, PlanSpec
from ppsr_core.validation import ReadOnlyArrays

#: Largest accepted difference between the interpolated arm path and the IK [rad].
MAX_INTERPOLATION_ERROR_RAD: float = 1e-5

#: Smallest accepted skin-to-focus distance [m] (the needle axis is undefined below).
MIN_DEPTH_M: float = 1e-3

#: Number of random instants at which the spline is checked by a direct IK solve.
N_DIRECT_CHECKS: int = 6


def _mm(length_m: float) -> str:
    """A length [m] for a message, in mm: 0.1 mm resolution, or 3 significant digits when
    it is absurdly large (a 1e300 m standoff must not print 300 digits)."""
    mm = float(length_m) * 1e3
    return f"{mm:.1f}" if abs(mm) < 1e6 else f"{mm:.3g}"


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Plan(ReadOnlyArrays):
    """Desired trajectories of both channels over t_plan in [0, n T], at the control rate.

    All arrays are read-only. N = ``spec.n_samples`` (both ends included), robot frame, SI.

    Attributes:
        spec: The validated PlanSpec this plan was built from.
        t: Planning-clock instants i / rate, shape (N,) [s].
        q_d: Desired joint positions, shape (N, 7): 6 arm joints [rad] + carriage [m].
        qd_d: Their time derivatives, shape (N, 7).
        qdd_d: Their second time derivatives, shape (N, 7).
        tip_d: Planned needle tip (FK of q_d), shape (N, 3) [m].
        skin_marker: M2 at each instant, shape (N, 3) [m].
        focus: The focus at each instant, shape (N, 3) [m].
        depth_d: Planned carriage travel p_d = q_d[:, 6] (0 = tip at the guide exit,
            standoff_m = tip at the skin), shape (N,) [m].
        skin_to_focus_m: D(t) = |focus - M2|, shape (N,) [m].
        insertion_start_s: T' on the sample grid [s].
        insertion_end_s: The instant the tip reaches the focus [s].
        feasibility: The feasibility report (JSON-ready dict; ``feasibility["feasible"]``).
        tre_at_focus_mm: Predicted TRE at the focus (max over both scans) or None.
        build_wall_s: Wall time build_plan took [s].
    """

    spec: PlanSpec
    t: np.ndarray
    q_d: np.ndarray
    qd_d: np.ndarray
    qdd_d: np.ndarray
    tip_d: np.ndarray
    skin_marker: np.ndarray
    focus: np.ndarray
    depth_d: np.ndarray
    skin_to_focus_m: np.ndarray
    insertion_start_s: float
    insertion_end_s: float
    feasibility: dict[str, Any]
    tre_at_focus_mm: float | None = None
    build_wall_s: float = 0.0
    _arm_spline: CubicSpline | None = field(default=None, repr=False, compare=False)

    @property
    def feasible(self) -> bool:
        """AND of every feasibility check."""
        return bool(self.feasibility["feasible"])

    @property
    def n_samples(self) -> int:
        """N, the number of control samples."""
        return int(self.t.shape[0])

    @property
    def dt_s(self) -> float:
        """Control period 1 / rate [s]."""
        return 1.0 / self.spec.control_rate_hz

    @property
    def duration_s(self) -> float:
        """n T [s]."""
        return self.spec.duration_s

    @property
    def arm_periodic(self) -> bool:
        """True when the arm path repeats every period (no heartbeat)."""
        return self.spec.heartbeat is None

    def arm_reference(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The interpolated arm path at arbitrary planning-clock instants.

        For a periodic plan (no heartbeat) any t >= 0 is allowed (the "hold" phase after the
        plan keeps tracking the periodic M2 path); otherwise t must lie in [0, n T].

        Args:
            t_s: Instants, shape (M,) [s].

        Returns:
            ``(q, qd, qdd)`` of the 6 arm joints, each shape (M, 6).
        """
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        if not np.all(np.isfinite(t)):
            raise InvalidInputError("t_s must be finite")
        if not self.arm_periodic and (t.min() < 0.0 or t.max() > self.duration_s + 1e-12):
            raise InvalidInputError(
                f"t_s outside [0, {self.duration_s:g}] s for a non-periodic plan",
                duration_s=self.duration_s,
            )
        if t.min() < 0.0 and self.arm_periodic:
            raise InvalidInputError("t_s must be >= 0")
        spline = self._arm_spline
        if spline is None:  # pragma: no cover - always set by build_plan
            raise PlanningError("this plan has no arm spline")
        return spline(t), spline(t, 1), spline(t, 2)

    def with_hold(self, hold_cycles: int = 2, robot: Any = None) -> Plan:
        """The same plan followed by ``hold_cycles`` periods of "hold" (``docs/timing.md``).

        The insertion keeps its timing (same T', same end), after which the carriage tracks
        standoff + D(t) so the tip stays on the moving focus while the arm keeps tracking M2.
        Over [0, n T] the result equals this plan (to the spline end conditions, < 1e-9 rad).

        Args:
            hold_cycles: Extra periods, even and >= 2 (the plan length stays an even n).
            robot: As for :func:`build_plan`.
        """
        if isinstance(hold_cycles, bool) or not isinstance(hold_cycles, int | np.integer):
            raise InvalidInputError(f"hold_cycles must be an integer, got {hold_cycles!r}")
        if hold_cycles < 2 or hold_cycles % 2:
            raise InvalidInputError(f"hold_cycles must be even and >= 2, got {hold_cycles}")
        spec = self.spec.replace(
            cycles=self.spec.cycles + int(hold_cycles),
            trigger_delay_s=self.spec.trigger_delay_s,
            insertion_cycles=self.spec.insertion_cycles,
            name=f"{self.spec.name}+hold",
        )
        return build_plan(spec, robot)

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary: exactly what ``ppsr plan --json`` prints."""
        spec = self.spec
        pts = spec.points
        out: dict[str, Any] = {
            "scenario": spec.name,
            "points_robot_m": {
                "skin_marker": {
                    "expiration": np.asarray(pts.skin_marker_expiration).tolist(),
                    "inhalation": np.asarray(pts.skin_marker_inhalation).tolist(),
                },
                "focus": {
                    "expiration": np.asarray(pts.focus_expiration).tolist(),
                    "inhalation": np.asarray(pts.focus_inhalation).tolist(),
                },
            },
            "depth_range_m": [
                float(self.skin_to_focus_m.min()),
                float(self.skin_to_focus_m.max()),
            ],
            "feasible": self.feasible,
            "feasibility": copy.deepcopy(self.feasibility),
            "duration_s": spec.duration_s,
            "cycles": spec.cycles,
            "period_s": spec.period_s,
            "control_rate_hz": spec.control_rate_hz,
            "n_samples": self.n_samples,
            "standoff_m": spec.standoff_m,
            "trigger_delay_s": spec.trigger_delay_s,
            "delay_samples": spec.delay_samples,
            "insertion_start_s": self.insertion_start_s,
            "insertion_end_s": self.insertion_end_s,
            "insertion_cycles": spec.insertion_cycles,
            "breathing": {
                "period_s": spec.period_s,
                "exponent_n": int(spec.breathing.exponent_n),
                "phase_rad": float(getattr(spec.breathing, "phase_rad", 0.0)),
                "hysteresis_mm": spec.hysteresis_mm,
            },
            "heartbeat": None
            if spec.heartbeat is None
            else {
                "rate_bpm": float(spec.heartbeat.rate_bpm),
                "amplitude_mm": float(spec.heartbeat.amplitude_mm),
                "skin_fraction": spec.skin_heartbeat_fraction,
            },
            "initial_joint_positions_rad": self.q_d[0, :6].tolist(),
            "final_joint_positions_rad": self.q_d[-1, :6].tolist(),
            "final_actuator_position_m": float(self.q_d[-1, 6]),
            "final_tip_to_focus_mm": float(np.linalg.norm(self.tip_d[-1] - self.focus[-1]) * 1e3),
            "build_wall_s": self.build_wall_s,
        }
        if spec.points_ct is not None:
            pc = spec.points_ct
            out["points_ct_m"] = {
                "skin_marker": {
                    "expiration": np.asarray(pc.skin_marker_expiration).tolist(),
                    "inhalation": np.asarray(pc.skin_marker_inhalation).tolist(),
                },
                "focus": {
                    "expiration": np.asarray(pc.focus_expiration).tolist(),
                    "inhalation": np.asarray(pc.focus_inhalation).tolist(),
                },
            }
        if spec.T_robot_ct is not None:
            out["T_robot_ct"] = np.asarray(spec.T_robot_ct).tolist()
        if self.tre_at_focus_mm is not None:
            out["tre_at_focus_mm"] = self.tre_at_focus_mm
        if spec.description:
            out["description"] = spec.description
        return out

    def trajectory(self, stride: int = 10) -> dict[str, list]:
        """Every ``stride``-th sample (the last sample always included) as lists.

        Returns:
            dict with ``t_s`` (M,), ``q_d`` (M, 7), ``qd_d`` (M, 7), ``p_d`` (M,),
            ``tip_d`` (M, 3), ``skin_marker`` (M, 3), ``focus`` (M, 3).
        """
        if isinstance(stride, bool) or not isinstance(stride, int | np.integer) or stride < 1:
            raise InvalidInputError(f"stride must be a positive integer, got {stride!r}")
        idx = np.arange(0, self.n_samples, int(stride))
        if idx[-1] != self.n_samples - 1:
            idx = np.append(idx, self.n_samples - 1)
        return {
            "t_s": self.t[idx].tolist(),
            "q_d": self.q_d[idx].tolist(),
            "qd_d": self.qd_d[idx].tolist(),
            "p_d": self.depth_d[idx].tolist(),
            "tip_d": self.tip_d[idx].tolist(),
            "skin_marker": self.skin_marker[idx].tolist(),
            "focus": self.focus[idx].tolist(),
        }


# --- arm channel ------------------------------------------------------------------------------


def _solve_chain(
    robot: Any,
    entries: np.ndarray,
    targets: np.ndarray,
    standoff_m: float,
    q_start: np.ndarray,
    t_s: np.ndarray,
    pulls: np.ndarray | None = None,
    breathing: np.ndarray | None = None,
) -> np.ndarray:
    """Warm-started IK along a grid; (M, 7) with the actuator column 0.

    ``pulls`` (M, 7), when given, replaces the warm start at each knot (used to close a
    periodic loop); otherwise each solve starts from the previous solution. ``breathing``
    (M,), the breathing fraction at each knot, is added to an UnreachableError's details.
    """
    out = np.empty((entries.shape[0], 7))
    q = np.array(q_start, dtype=float)
    q[6] = 0.0
    for i in range(entries.shape[0]):
        q_init = q if pulls is None else pulls[i]
        try:
            q = robot.solve_guide_ik(entries[i], targets[i], standoff_m, q_init)
        except UnreachableError as exc:
            exc.details.setdefault("t_plan_s", float(t_s[i]))
            exc.details.setdefault("entry_point_m", np.asarray(entries[i]).tolist())
            exc.details.setdefault("target_m", np.asarray(targets[i]).tolist())
            if breathing is not None:
                exc.details.setdefault("breathing_fraction", float(breathing[i]))
            exc.message = f"{exc.message} (at t_plan = {t_s[i]:.3f} s)"
            exc.args = (exc.message,)
            raise
        q = np.array(q, dtype=float)
        q[6] = 0.0
        out[i] = q
    return out


def _points_at(phys: Any, t_phys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return (
        np.asarray(phys.skin_marker(t_phys), dtype=float).reshape(-1, 3),
        np.asarray(phys.focus(t_phys), dtype=float).reshape(-1, 3),
    )


def _arm_path(
    spec: PlanSpec, robot: Any, phys: Any, ik_rate_hz: float
) -> tuple[CubicSpline, np.ndarray, np.ndarray]:
    """Solve the IK on a coarse grid and fit the spline. Returns (spline, t_knots, q_knots)."""
    offset = spec.t_phys_offset_s
    periodic = spec.heartbeat is None
    span = spec.period_s if periodic else spec.duration_s
    m = max(8, int(np.ceil(span * ik_rate_hz - 1e-9)))
    t_k = np.linspace(0.0, span, m + 1)
    entries, targets = _points_at(phys, t_k + offset)
    frac_k = np.asarray(spec.breathing.fraction(t_k + offset), dtype=float).reshape(-1)
    q0 = np.asarray(spec.q_seed if spec.q_seed is not None else robot.q_home, dtype=float)
    if periodic:
        # Settle onto the periodic branch: the first solve from the seed may move the roll a
        # lot; start the loop from the solution at t = 0 so closure only sees the holonomy.
        q_first = _solve_chain(
            robot, entries[:1], targets[:1], spec.standoff_m, q0, t_k[:1], breathing=frac_k
        )[0]
        q_k = _solve_chain(robot, entries, targets, spec.standoff_m, q_first, t_k, breathing=frac_k)
        gap = q_k[-1] - q_k[0]
        if np.max(np.abs(gap)) > 1e-9:
            # Spread the closure gap over the loop and re-solve pulled toward the corrected path.
            frac = (t_k / span)[:, None]
            pulls = q_k - frac * gap[None, :]
            pulls[:, 6] = 0.0
            q_k = _solve_chain(robot, entries, targets, spec.standoff_m, q_k[0], t_k, pulls)
        gap = q_k[-1, :6] - q_k[0, :6]
        if np.max(np.abs(gap)) > MAX_INTERPOLATION_ERROR_RAD:
            raise PlanningError(
                "the arm path does not close over one breathing period "
                f"(gap {np.max(np.abs(gap)):.2e} rad)",
                gap_rad=gap.tolist(),
            )
        q_k[-1, :6] = q_k[0, :6]
        spline = CubicSpline(t_k, q_k[:, :6], axis=0, bc_type="periodic")
    else:
        q_k = _solve_chain(robot, entries, targets, spec.standoff_m, q0, t_k, breathing=frac_k)
        spline = CubicSpline(t_k, q_k[:, :6], axis=0, bc_type="not-a-knot")
    return spline, t_k, q_k


class _FastFK:
    """Forward kinematics of the guide and tip frames on a private ``pin.Data``.

    ``PPSRRobot``'s validated per-call wrappers cost more than the kinematics itself; the
    planner evaluates thousands of configurations it built itself, so it calls pinocchio
    directly on the robot's model (its own Data: no state shared with the robot instance).
    """

    def __init__(self, robot: Any) -> None:
        import pinocchio as pin

        self._pin = pin
        self._model = robot.model
        self._data = self._model.createData()
        self._guide = int(robot.frame_id("needle_guide"))
        self._tip = int(robot.frame_id("needle_tip"))

    def guide(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Guide origins (M, 3) and axes (M, 3) for configurations q (M, 7)."""
        pin, model, data, fid = self._pin, self._model, self._data, self._guide
        origin = np.empty((q.shape[0], 3))
        axis = np.empty((q.shape[0], 3))
        for i in range(q.shape[0]):
            pin.forwardKinematics(model, data, q[i])
            M = pin.updateFramePlacement(model, data, fid)
            origin[i] = M.translation
            axis[i] = M.rotation[:, 2]
        return origin, axis

    def tip(self, q: np.ndarray) -> np.ndarray:
        """Needle-tip positions (M, 3) for configurations q (M, 7)."""
        pin, model, data, fid = self._pin, self._model, self._data, self._tip
        out = np.empty((q.shape[0], 3))
        for i in range(q.shape[0]):
            pin.forwardKinematics(model, data, q[i])
            out[i] = pin.updateFramePlacement(model, data, fid).translation
        return out


def _guide_residual(
    fk: _FastFK, q_arm: np.ndarray, m2: np.ndarray, foc: np.ndarray, standoff_m: float
) -> float:
    """Largest guide-task residual (position [m] or axis angle [rad]) over the samples."""
    q = np.zeros((q_arm.shape[0], 7))
    q[:, :6] = q_arm
    origin, axis = fk.guide(q)
    rel = foc - m2
    u = rel / np.linalg.norm(rel, axis=1)[:, None]
    pos = np.linalg.norm(origin - (m2 - standoff_m * u), axis=1)
    ang = np.arctan2(np.linalg.norm(np.cross(axis, u), axis=1), np.einsum("ij,ij->i", axis, u))
    return float(max(pos.max(), np.abs(ang).max()))


def _interpolation_error(
    spec: PlanSpec,
    robot: Any,
    fk: _FastFK,
    phys: Any,
    spline: CubicSpline,
    t_k: np.ndarray,
    q_k: np.ndarray,
) -> tuple[float, float]:
    """(max |q_spline - q_IK| at random instants [rad], max guide residual at midpoints)."""
    offset = spec.t_phys_offset_s
    rng = np.random.default_rng(12345)
    t_mid = 0.5 * (t_k[:-1] + t_k[1:])
    m2_mid, f_mid = _points_at(phys, t_mid + offset)
    residual = _guide_residual(fk, spline(t_mid), m2_mid, f_mid, spec.standoff_m)
    n_chk = min(N_DIRECT_CHECKS, t_k.shape[0] - 1)
    idx = rng.choice(t_k.shape[0] - 1, size=n_chk, replace=False)
    t_chk = t_k[idx] + rng.uniform(0.2, 0.8, size=n_chk) * (t_k[idx + 1] - t_k[idx])
    m2_c, f_c = _points_at(phys, t_chk + offset)
    q_sp = spline(t_chk)
    err = 0.0
    for j in range(n_chk):
        q_ik = robot.solve_guide_ik(m2_c[j], f_c[j], spec.standoff_m, q_k[idx[j]])
        err = max(err, float(np.max(np.abs(np.asarray(q_ik)[:6] - q_sp[j]))))
    return err, residual


# --- feasibility -----------------------------------------------------------------------------


def _feasibility(
    spec: PlanSpec,
    robot: Any,
    q: np.ndarray,
    qd: np.ndarray,
    qdd: np.ndarray,
    depth_range: tuple[float, float],
    interp_err: float,
    residual: float,
    ik_rate_hz: float,
) -> dict[str, Any]:
    lower = np.asarray(robot.lower, dtype=float)
    upper = np.asarray(robot.upper, dtype=float)
    vlim = np.asarray(robot.velocity_limit, dtype=float)
    stroke = float(robot.stroke_m)
    margin = np.minimum(q[:, :6].min(axis=0) - lower[:6], upper[:6] - q[:, :6].max(axis=0))
    peak_v = np.abs(qd[:, :6]).max(axis=0)
    peak_a = np.abs(qdd[:, :6]).max(axis=0)
    p = q[:, 6]
    peak_pv = float(np.abs(qd[:, 6]).max())
    peak_pa = float(np.abs(qdd[:, 6]).max())
    checks = {
        "reachable": True,
        "joint_limits_ok": bool(np.all(margin > 0.0)),
        "joint_speed_ok": bool(np.all(peak_v <= vlim[:6])),
        "joint_acceleration_ok": bool(np.all(peak_a <= spec.joint_acceleration_limit_rad_s2)),
        "depth_within_stroke": bool(p.min() >= 0.0 and p.max() <= stroke),
        "carriage_speed_ok": bool(peak_pv <= vlim[6]),
        "carriage_acceleration_ok": bool(peak_pa <= spec.carriage_acceleration_limit_m_s2),
        "interpolation_ok": bool(interp_err <= MAX_INTERPOLATION_ERROR_RAD),
    }
    report: dict[str, Any] = {
        "feasible": all(checks.values()),
        **checks,
        "joint_limit_margin_rad": margin.tolist(),
        "peak_joint_speed_rad_s": peak_v.tolist(),
        "joint_speed_limit_rad_s": vlim[:6].tolist(),
        "peak_joint_acceleration_rad_s2": peak_a.tolist(),
        "joint_acceleration_limit_rad_s2": spec.joint_acceleration_limit_rad_s2,
        "depth_range_m": list(depth_range),
        "max_carriage_position_m": float(p.max()),
        "stroke_m": stroke,
        "stroke_margin_m": float(stroke - p.max()),
        "peak_carriage_speed_m_s": peak_pv,
        "carriage_speed_limit_m_s": float(vlim[6]),
        "peak_carriage_acceleration_m_s2": peak_pa,
        "carriage_acceleration_limit_m_s2": spec.carriage_acceleration_limit_m_s2,
        "interpolation_error_rad": interp_err,
        "guide_residual_max": residual,
        "ik_rate_hz": ik_rate_hz,
    }
    return report


# --- the builder ------------------------------------------------------------------------------


def build_plan(spec: PlanSpec, robot: Any = None) -> Plan:
    """Build the desired trajectories of both channels and the feasibility report.

    Args:
        spec: The validated plan specification (robot frame).
        robot: A ``PPSRRobot``; None -> a private copy of ``default_robot()``, so concurrent
            calls (e.g. server threads) never share a ``pin.Data``. A robot passed in is used
            as is: give each thread its own (``robot.copy()``).

    Returns:
        The Plan.

    Raises:
        UnreachableError: The guide IK fails at some instant (``details`` carry ``reason``,
            ``t_plan_s``, the entry point and the target).
        DepthBeyondStrokeError: standoff + |focus - M2| exceeds the actuator stroke.
        PlanningError: The focus comes within 1 mm of the skin point, or the arm path cannot
            be closed or interpolated.
    """
    t_start = time.perf_counter()
    if not isinstance(spec, PlanSpec):
        raise InvalidInputError(f"spec must be a PlanSpec, got {type(spec).__name__}")
    if robot is None:
        from ppsr_core.robot import default_robot

        robot = default_robot().copy()
    phys = spec.physiology()
    rate = spec.control_rate_hz
    n = spec.n_samples
    t = np.arange(n) / rate
    t_phys = t + spec.t_phys_offset_s

    # Points and the skin-to-focus distance at the control rate (analytic derivatives).
    m2 = np.asarray(phys.skin_marker(t_phys), dtype=float).reshape(n, 3)
    foc = np.asarray(phys.focus(t_phys), dtype=float).reshape(n, 3)
    rel = foc - m2
    rel_d = np.asarray(phys.focus_vel(t_phys)) - np.asarray(phys.skin_marker_vel(t_phys))
    rel_dd = np.asarray(phys.focus_acc(t_phys)) - np.asarray(phys.skin_marker_acc(t_phys))
    dist = np.linalg.norm(rel, axis=1)
    if dist.min() < MIN_DEPTH_M:
        i = int(np.argmin(dist))
        raise PlanningError(
            f"the focus comes within {dist[i] * 1e3:.2f} mm of the skin point at t_plan = "
            f"{t[i]:.3f} s: no needle axis",
            t_plan_s=float(t[i]),
            distance_m=float(dist[i]),
        )
    d, d_dot, d_ddot = distance_derivatives(rel, rel_d.reshape(n, 3), rel_dd.reshape(n, 3))

    # Actuator channel.
    ramp = InsertionRamp(spec.insertion_start_s, spec.insertion_end_s, spec.blend_s)
    p, p_dot, p_ddot = carriage_profile(ramp, t, spec.standoff_m, d, d_dot, d_ddot)
    stroke = float(robot.stroke_m)
    if p.max() > stroke:
        i = int(np.argmax(p))
        raise DepthBeyondStrokeError(
            f"the needle must travel {_mm(p[i])} mm (standoff {_mm(spec.standoff_m)} mm"
            f" + depth {_mm(d[i])} mm) but the stroke is {_mm(stroke)} mm",
            required_m=float(p[i]),
            stroke_m=stroke,
            t_plan_s=float(t[i]),
        )

    # Arm channel: coarse IK + spline, refined until the interpolation is accurate enough.
    fk = _FastFK(robot)
    ik_rate = spec.ik_rate_hz
    while True:
        spline, t_k, q_k = _arm_path(spec, robot, phys, ik_rate)
        interp_err, residual = _interpolation_error(spec, robot, fk, phys, spline, t_k, q_k)
        if interp_err <= MAX_INTERPOLATION_ERROR_RAD or ik_rate * 2.0 > rate:
            break
        ik_rate *= 2.0

    q_d = np.empty((n, 7))
    qd_d = np.empty((n, 7))
    qdd_d = np.empty((n, 7))
    q_d[:, :6] = spline(t)
    qd_d[:, :6] = spline(t, 1)
    qdd_d[:, :6] = spline(t, 2)
    q_d[:, 6] = p
    qd_d[:, 6] = p_dot
    qdd_d[:, 6] = p_ddot

    tip = fk.tip(q_d)

    feas = _feasibility(
        spec,
        robot,
        q_d,
        qd_d,
        qdd_d,
        (float(d.min()), float(d.max())),
        interp_err,
        residual,
        ik_rate,
    )

    tre = None
    if spec.registration is not None:
        tre = _tre_at_focus_mm(spec)

    return Plan(
        spec=spec,
        t=_ro(t),
        q_d=_ro(q_d),
        qd_d=_ro(qd_d),
        qdd_d=_ro(qdd_d),
        tip_d=_ro(tip),
        skin_marker=_ro(m2),
        focus=_ro(foc),
        depth_d=_ro(p),
        skin_to_focus_m=_ro(d),
        insertion_start_s=spec.insertion_start_s,
        insertion_end_s=spec.insertion_end_s,
        feasibility=feas,
        tre_at_focus_mm=tre,
        build_wall_s=time.perf_counter() - t_start,
        _arm_spline=spline,
    )


def _tre_at_focus_mm(spec: PlanSpec) -> float:
    """Predicted TRE at the focus, max over both scans [mm]."""
    reg = spec.registration
    if spec.points_ct is not None:
        targets = np.array([spec.points_ct.focus_expiration, spec.points_ct.focus_inhalation])
    elif spec.T_robot_ct is not None:
        T_ct_robot = np.linalg.inv(np.asarray(spec.T_robot_ct))
        pts = np.array([spec.points.focus_expiration, spec.points.focus_inhalation])
        targets = pts @ T_ct_robot[:3, :3].T + T_ct_robot[:3, 3]
    else:
        raise PlanningError("a registration needs points_ct or T_robot_ct to place the focus")
    tre = np.asarray(reg.tre_mm(targets), dtype=float).reshape(-1)
    return float(tre.max())


__all__ = ["Plan", "build_plan", "POINT_FIELDS"]
