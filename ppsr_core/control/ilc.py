"""Dual-channel PD-type iterative learning control (paper sections 4, 5 and 8).

Each iteration runs the closed loop of both channels over the whole plan from the plan's
initial state, on the plant of ``plant.py``, with the learned feed-forward ``u_k``:

* arm: ``tau = rnea_ctrl(q, q', q''_d + Kp e + Kd e' + u_k)``;
* actuator: ``F = Kp_m e + Kd_m e' + u_k``.

Then both inputs learn from the error of that iteration (``gains.py`` for the discrete form)::

    u_{k+1}(t) = (1 - gamma) u_k(t) + Kp_ilc e_{k+1}(t + lead) + Kd_ilc e'_{k+1}(t + lead)

followed by the optional zero-phase Q-filter. Errors, tip errors (vectorised FK of the
recorded joints, on a stride) and the update are computed after the iteration, never in the
loop.

The hot loop (``_FusedLoop``) keeps the whole iteration in one preallocated workspace; per
step it makes the two pinocchio calls (RNEA of the controller's model, ABA of the true model)
and two calls of compiled glue (``_kernels``, numba): add the plant-side offset (carriage PD
force, friction, disturbance, learned input) to the RNEA torques, and integrate (semi-implicit
Euler), record the sample and prepare the next acceleration command and offset. Everything
per sample that does not depend on the state is precomputed vectorised before the iteration.
Cancellation and divergence are checked every ``CHECK_EVERY`` steps. ``reference_iteration``
runs the same laws step-wise in plain numpy (the tests check both agree).
"""

from __future__ import annotations

import functools
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import pinocchio as pin
from scipy.signal import butter, filtfilt

from ppsr_core._arrays import readonly_copy as _ro
from ppsr_core.control.gains import Gains
from ppsr_core.control.kinematics import BatchFrameFK
from ppsr_core.control.plant import Plant, PlantConfig
from ppsr_core.control.stability import check_stable
from ppsr_core.errors import CancelledError, DivergenceError, InvalidInputError

#: Steps between two checks of the cancel event and of the state (finite, within limits).
CHECK_EVERY = 50


class Trajectory(Protocol):
    """What the learner needs from a plan (``planning.Plan`` satisfies it).

    Attributes:
        t: Sample instants, shape (N,), uniform [s].
        q_d, qd_d, qdd_d: Desired joints and derivatives, shape (N, 7).
        tip_d: Desired needle tip, shape (N, 3) [m].
    """

    t: np.ndarray
    q_d: np.ndarray
    qd_d: np.ndarray
    qdd_d: np.ndarray
    tip_d: np.ndarray


@dataclass(frozen=True)
class IterationRecord:
    """Errors of one learning iteration (against the plan, over the whole horizon).

    Attributes:
        iteration: 1-based iteration number.
        joint_error_max_rad: max |q_d - q| of the 6 arm joints, 6 values [rad].
        joint_error_rms_rad: RMS of the same, 6 values [rad].
        actuator_error_max_mm: max |p_d - p| of the carriage [mm].
        actuator_error_rms_mm: RMS of the same [mm].
        tip_error_max_mm: max |tip - tip_d| (FK of the recorded joints) [mm].
        tip_error_rms_mm: RMS of the same [mm].
        wall_s: Wall time of the iteration (loop, errors and update) [s].
    """

    iteration: int
    joint_error_max_rad: tuple[float, ...]
    joint_error_rms_rad: tuple[float, ...]
    actuator_error_max_mm: float
    actuator_error_rms_mm: float
    tip_error_max_mm: float
    tip_error_rms_mm: float
    wall_s: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return {
            "iteration": self.iteration,
            "joint_error_max_rad": list(self.joint_error_max_rad),
            "joint_error_rms_rad": list(self.joint_error_rms_rad),
            "actuator_error_max_mm": self.actuator_error_max_mm,
            "actuator_error_rms_mm": self.actuator_error_rms_mm,
            "tip_error_max_mm": self.tip_error_max_mm,
            "tip_error_rms_mm": self.tip_error_rms_mm,
            "wall_s": self.wall_s,
        }


@dataclass(frozen=True)
class DivergenceGuard:
    """When learning is declared divergent.

    Per channel (6 joint errors, the actuator error): the error grew for ``patience``
    consecutive iterations and is above ``factor`` times its best so far (and above the
    floor, so rounding noise after convergence never counts). Independently, any non-finite
    value, a joint leaving its limits by more than the margin, or an error above the caps.

    Attributes:
        factor: Growth over the best error that counts as divergence.
        patience: Consecutive growing iterations needed.
        joint_limit_margin_rad: Allowed excursion of an arm joint past its limits [rad].
        actuator_limit_margin_m: Allowed excursion of the carriage past its limits [m].
        floor_rad: Joint errors below this never count as growing [rad].
        floor_mm: Actuator errors below this never count as growing [mm].
        joint_error_cap_rad: A joint error above this is divergence at once [rad].
        actuator_error_cap_mm: An actuator error above this is divergence at once [mm].
    """

    factor: float = 2.0
    patience: int = 3
    joint_limit_margin_rad: float = 0.2
    actuator_limit_margin_m: float = 0.02
    floor_rad: float = 1e-6
    floor_mm: float = 1e-3
    joint_error_cap_rad: float = 1.0
    actuator_error_cap_mm: float = 100.0

    def __post_init__(self) -> None:
        if not (self.factor > 1.0 and self.patience >= 1):
            raise InvalidInputError("DivergenceGuard needs factor > 1 and patience >= 1")


@dataclass(frozen=True)
class LearningResult:
    """Outcome of ``learn``.

    Attributes:
        records: One IterationRecord per iteration run.
        t: Sample instants, shape (N,) [s].
        q: Joints of the last iteration, shape (N, 7) (read-only): the learned paths P', D'.
        v: Joint velocities of the last iteration, shape (N, 7).
        u_applied: Feed-forward applied in the last iteration, shape (N, 7)
            (arm [rad/s^2], carriage [N]).
        u_next: Feed-forward after the last update (input of a further iteration), (N, 7).
        q_d: The plan's desired joints, shape (N, 7).
        gains: The gains of the last iteration.
        plant_config: The plant configuration learned on.
        stop_reason: ``"iterations"`` or ``"tolerance"``.
        wall_s: Total wall time [s].
    """

    records: tuple[IterationRecord, ...]
    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    u_applied: np.ndarray
    u_next: np.ndarray
    q_d: np.ndarray
    gains: Gains
    plant_config: PlantConfig
    stop_reason: str
    wall_s: float

    @property
    def iterations(self) -> int:
        """Number of iterations run."""
        return len(self.records)

    def history(self) -> list[dict[str, Any]]:
        """The records as JSON-ready dicts."""
        return [r.to_dict() for r in self.records]

    def final(self) -> dict[str, Any]:
        """The paper's Tables 1-3 form: state at the final time of the last iteration."""
        q, qd = self.q[-1], self.q_d[-1]
        return {
            "joint_positions_rad": [float(x) for x in q[:6]],
            "expected_joint_positions_rad": [float(x) for x in qd[:6]],
            "joint_errors_rad": [float(x) for x in (qd[:6] - q[:6])],
            "actuator_position_m": float(q[6]),
            "expected_actuator_position_m": float(qd[6]),
            "actuator_error_m": float(qd[6] - q[6]),
        }


class _FusedLoop:
    """Preallocated workspace of one horizon; runs one closed-loop iteration.

    Per step two pinocchio calls and two compiled glue calls (``_kernels``): RNEA of the
    controller's model on the prepared acceleration command, the plant-side offset added,
    ABA of the true model, then semi-implicit Euler that records the sample and prepares the
    next command and offset. Everything per sample that does not depend on the state (the
    learned input, desired trajectories, disturbance) is precomputed in two (N, 7) constants.
    """

    def __init__(self, plant: Plant, n_samples: int) -> None:
        from ppsr_core.control import _kernels

        self.kernels = _kernels
        self.plant = plant
        self.n = n = n_samples
        self.work = w = np.zeros((n + _kernels.EXTRA_ROWS, _kernels.WIDTH))
        self.q, self.v, self.a_cmd = w[n, :7], w[n + 1, :7], w[n + 2, :7]
        self.chunks = [range(s, min(s + CHECK_EVERY, n - 1)) for s in range(0, n - 1, CHECK_EVERY)]

    @property
    def q_record(self) -> np.ndarray:
        """Recorded joints of the last run, shape (N, 7) (a view)."""
        return self.work[: self.n, 0:7]

    @property
    def v_record(self) -> np.ndarray:
        """Recorded joint velocities of the last run, shape (N, 7) (a view)."""
        return self.work[: self.n, 7:14]

    def run(
        self,
        q0: np.ndarray,
        v0: np.ndarray,
        c_acc: np.ndarray,
        c_plant: np.ndarray,
        kp: np.ndarray,
        kd: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        cancel: threading.Event | None,
    ) -> str | None:
        """One iteration from (q0, v0); None, or "cancelled"/"non_finite"/"joint_limit".

        Args:
            c_acc: Per-sample constant of the RNEA acceleration command, (N, 7): the command
                is ``c_acc - Kp q - Kd q'`` on the arm joints, ``c_acc`` on the carriage.
            c_plant: Per-sample constant of the plant-side offset, (N, 7): the offset is
                ``c_plant - Fv q' - Fc tanh(q' / eps)``, minus ``Kp q + Kd q'`` on the
                carriage (its PD).
        """
        p, n, w = self.plant, self.n, self.work
        w[:n, 14:21] = c_acc
        w[:n, 21:28] = c_plant
        w[n + 5, :7] = kp
        w[n + 6, :7] = kd
        w[n + 7, :7] = p.viscous
        w[n + 8, :7] = p.coulomb
        w[n + 9, :7] = p.inv_eps
        w[n + 10, 0] = p.dt_s
        shape0 = np.tanh(v0 * p.inv_eps)
        ac0 = c_acc[0] - kp * q0 - kd * v0
        ac0[6] = c_acc[0, 6]
        p0 = c_plant[0] - p.viscous * v0 - p.coulomb * shape0
        p0[6] -= kp[6] * q0[6] + kd[6] * v0[6]
        w[n, :7], w[n + 1, :7], w[n + 2, :7], w[n + 3, :7], w[n + 4, :7] = q0, v0, ac0, p0, shape0
        w[0, 0:7], w[0, 7:14] = q0, v0
        center = 0.5 * (lower + upper)
        half = 0.5 * (upper - lower)

        rnea, aba = pin.rnea, pin.aba
        add_offset, integrate = self.kernels.add_plant_offset, self.kernels.integrate
        mc, dc, mp, dp = p.ctrl_model, p.ctrl_data, p.model, p.data
        q, v, ac = self.q, self.v, self.a_cmd
        for steps in self.chunks:
            if cancel is not None and cancel.is_set():
                return "cancelled"
            for i in steps:
                tau = rnea(mc, dc, q, v, ac)
                add_offset(tau, w)
                integrate(i, aba(mp, dp, q, v, tau), w)
            if not (np.abs(q - center) <= half).all():
                return "non_finite" if not np.isfinite(w[n : n + 2, :7]).all() else "joint_limit"
        return None


def _check_plan(plan: Any) -> tuple[np.ndarray, ...]:
    try:
        t = np.asarray(plan.t, dtype=float)
        q_d = np.asarray(plan.q_d, dtype=float)
        qd_d = np.asarray(plan.qd_d, dtype=float)
        qdd_d = np.asarray(plan.qdd_d, dtype=float)
        tip_d = np.asarray(plan.tip_d, dtype=float)
    except AttributeError as exc:
        raise InvalidInputError(
            f"plan lacks {exc.name!r} (needs t, q_d, qd_d, qdd_d, tip_d)"
        ) from None
    n = t.shape[0] if t.ndim == 1 else -1
    if n < 3:
        raise InvalidInputError("plan.t must be a 1-D array of at least 3 instants")
    for name, arr, width in (
        ("q_d", q_d, 7),
        ("qd_d", qd_d, 7),
        ("qdd_d", qdd_d, 7),
        ("tip_d", tip_d, 3),
    ):
        if arr.shape != (n, width):
            raise InvalidInputError(f"plan.{name} must have shape ({n}, {width}), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise InvalidInputError(f"plan.{name} has non-finite values")
    dts = np.diff(t)
    dt = float(dts.mean())
    if not (dt > 0 and np.allclose(dts, dt, rtol=1e-6, atol=1e-12)):
        raise InvalidInputError("plan.t must be uniformly spaced and increasing")
    return t, q_d, qd_d, qdd_d, tip_d, np.array(dt)


def _butter(gains: Gains, dt: float) -> tuple[np.ndarray, np.ndarray] | None:
    if gains.q_filter_hz <= 0.0:
        return None
    wn = gains.q_filter_hz / (0.5 / dt)
    if wn >= 1.0:
        return None
    return _butter_cached(int(gains.q_filter_order), float(wn))


@functools.lru_cache(maxsize=32)
def _butter_cached(order: int, wn: float) -> tuple[np.ndarray, np.ndarray]:
    b, a = butter(order, wn)
    return b, a


def ilc_update(
    u: np.ndarray, e: np.ndarray, ed: np.ndarray, gains: Gains, dt_s: float
) -> np.ndarray:
    """The PD-type learning law of both channels, vectorised over the horizon.

    Args:
        u: Input of the iteration just run, shape (N, 7).
        e, ed: Its position and velocity errors q_d - q, q'_d - q', shape (N, 7).
        gains: Learning gains (``*_ilc_*``, ``q_filter_*``, ``ilc_lead_steps``).
        dt_s: Sample period [s].

    Returns:
        The input of the next iteration, shape (N, 7).
    """
    lead = int(gains.ilc_lead_steps)
    if lead:
        e = np.concatenate([e[lead:], np.repeat(e[-1:], lead, axis=0)])
        ed = np.concatenate([ed[lead:], np.repeat(ed[-1:], lead, axis=0)])
    u_next = (1.0 - gains.forgetting7()) * u + gains.ilc_kp7() * e + gains.ilc_kd7() * ed
    ba = _butter(gains, dt_s)
    if ba is not None and u_next.shape[0] > 3 * max(len(ba[0]), len(ba[1])):
        u_next = filtfilt(ba[0], ba[1], u_next, axis=0)
    return u_next


class _Divergence:
    def __init__(self, guard: DivergenceGuard) -> None:
        self.g = guard
        self.best: np.ndarray | None = None
        self.prev: np.ndarray | None = None
        self.growing = np.zeros(7, dtype=int)

    def check(self, rec: IterationRecord) -> str | None:
        g = self.g
        c = np.array([*rec.joint_error_max_rad, rec.actuator_error_max_mm])
        if not np.all(np.isfinite(c)) or not math.isfinite(rec.tip_error_max_mm):
            return "non_finite"
        if max(rec.joint_error_max_rad) > g.joint_error_cap_rad or (
            rec.actuator_error_max_mm > g.actuator_error_cap_mm
        ):
            return "error_cap"
        floor = np.array([g.floor_rad] * 6 + [g.floor_mm])
        if self.prev is not None and self.best is not None:
            grew = (c > self.prev) & (c > floor)
            self.growing = np.where(grew, self.growing + 1, 0)
            if np.any((self.growing >= g.patience) & (c > g.factor * self.best)):
                return "growing"
        self.best = c if self.best is None else np.minimum(self.best, c)
        self.prev = c
        return None


def learn(
    plan: Trajectory,
    gains: Gains | None = None,
    iterations: int = 20,
    *,
    robot: Any = None,
    plant: Plant | PlantConfig | None = None,
    tolerance_mm: float | None = None,
    on_iteration: Callable[[IterationRecord], None] | None = None,
    cancel: threading.Event | None = None,
    gains_provider: Callable[[], Gains] | None = None,
    guard: DivergenceGuard | None = None,
    u_init: np.ndarray | None = None,
    tip_stride: int = 5,
) -> LearningResult:
    """Learn both channels' feed-forward over the plan by PD-type ILC.

    Args:
        plan: The desired trajectories (``planning.Plan`` or any ``Trajectory``).
        gains: Gains (defaults: ``Gains()``); ignored when ``gains_provider`` is given.
        iterations: Number of iterations, 1..1000 (fewer when the tolerance is met).
        robot: The true robot (default: ``ppsr_core.robot.default_robot()``).
        plant: A Plant, or a PlantConfig for a new one (default ``PlantConfig()``).
        tolerance_mm: Stop once the tip and actuator errors of an iteration are both below.
        on_iteration: Called with each IterationRecord after its iteration.
        cancel: Set it to stop: checked between iterations and every ``CHECK_EVERY`` steps.
        gains_provider: Read before each iteration (feedback gains) and before each update
            (learning gains), so gains can change while learning.
        guard: Divergence criteria (default ``DivergenceGuard()``).
        u_init: Initial feed-forward, shape (N, 7) (default zeros).
        tip_stride: FK of the tip every ``tip_stride`` samples (and the last one).

    Returns:
        The LearningResult.

    Raises:
        InvalidInputError: Bad plan, gains or options; ``UnstableGainsError`` for feedback
            gains whose discrete loop is unstable at the plan's rate (``control.stability``).
        DivergenceError: ``details["history"]`` (records so far), ``details["reason"]``.
        CancelledError: ``details["history"]``, ``details["iteration"]``.
    """
    t, q_d, qd_d, qdd_d, tip_d, dt_arr = _check_plan(plan)
    dt = float(dt_arr)
    n = t.shape[0]
    if isinstance(iterations, bool) or not isinstance(iterations, int | np.integer):
        raise InvalidInputError("iterations must be an integer")
    if not 1 <= int(iterations) <= 1000:
        raise InvalidInputError(f"iterations must lie in [1, 1000], got {iterations}")
    if tolerance_mm is not None and not (math.isfinite(tolerance_mm) and tolerance_mm > 0):
        raise InvalidInputError("tolerance_mm must be a positive number")
    if not (isinstance(tip_stride, int) and tip_stride >= 1):
        raise InvalidInputError("tip_stride must be a positive integer")
    if robot is None:
        from ppsr_core.robot import default_robot

        robot = default_robot()
    if isinstance(plant, Plant):
        if abs(plant.dt_s - dt) > 1e-12:
            raise InvalidInputError(f"plant dt {plant.dt_s} s differs from the plan's {dt} s")
        the_plant = plant
    else:
        the_plant = Plant(robot, plant, dt_s=dt)
    guard = guard or DivergenceGuard()
    provider = gains_provider or (lambda: gains if gains is not None else Gains())
    # unstable feedback at this rate would only end in a runaway: refuse before the first step
    check_stable(
        provider(),
        1.0 / dt,
        robot=robot,
        carriage_viscous_n_s_m=the_plant.config.viscous_friction[6],
    )

    u = np.zeros((n, 7)) if u_init is None else np.array(u_init, dtype=float)
    if u.shape != (n, 7) or not np.all(np.isfinite(u)):
        raise InvalidInputError(f"u_init must be a finite ({n}, 7) array")

    lower = np.asarray(robot.lower, dtype=float).copy()
    upper = np.asarray(robot.upper, dtype=float).copy()
    margin = np.array([guard.joint_limit_margin_rad] * 6 + [guard.actuator_limit_margin_m])
    lower -= margin
    upper += margin

    tau_d = the_plant.disturbance(t, q_d)
    fk = BatchFrameFK(the_plant.model, "needle_tip")
    idx = np.arange(0, n, tip_stride)
    if idx[-1] != n - 1:
        idx = np.append(idx, n - 1)
    # The workspace is built once per plant and horizon, then reused.
    cache = the_plant.loop_cache
    loop = cache.get(n)
    if loop is None:
        loop = cache[n] = _FusedLoop(the_plant, n)
    records: list[IterationRecord] = []
    div = _Divergence(guard)
    t_start = time.perf_counter()
    stop_reason = "iterations"
    g = provider()
    q_last = v_last = None
    u_applied = u
    for k in range(1, int(iterations) + 1):
        if cancel is not None and cancel.is_set():
            raise CancelledError(
                "learning cancelled", history=[r.to_dict() for r in records], iteration=k
            )
        t_it = time.perf_counter()
        g = provider()
        kp, kd = g.feedback_kp7(), g.feedback_kd7()
        c_acc = qdd_d + u + kp * q_d + kd * qd_d
        c_acc[:, 6] = qdd_d[:, 6]
        c_plant = -tau_d
        c_plant[:, 6] += kp[6] * q_d[:, 6] + kd[6] * qd_d[:, 6] + u[:, 6]
        stopped = loop.run(q_d[0], qd_d[0], c_acc, c_plant, kp, kd, lower, upper, cancel)
        if stopped == "cancelled":
            raise CancelledError(
                "learning cancelled", history=[r.to_dict() for r in records], iteration=k
            )
        if stopped is not None:
            raise DivergenceError(
                f"learning diverged in iteration {k} ({stopped.replace('_', ' ')})",
                history=[r.to_dict() for r in records],
                reason=stopped,
                iteration=k,
            )
        q = loop.q_record
        v = loop.v_record
        e = q_d - q
        # e' of the learning law: backward difference of e. The plant is integrated with
        # semi-implicit Euler, so v_i = (q_i - q_{i-1}) / dt exactly and this equals the
        # measured velocity against the discretely consistent desired velocity; against the
        # analytic qd_d instead the learning would settle where Kp e = -Kd (dt / 2) q''_d.
        ed = np.diff(e, axis=0, prepend=e[:1]) / dt
        tip_err_mm = 1e3 * np.linalg.norm(fk.positions(q[idx]) - tip_d[idx], axis=1)
        u_applied = u
        g_upd = provider()
        u = ilc_update(u, e, ed, g_upd, dt)
        rec = IterationRecord(
            iteration=k,
            joint_error_max_rad=tuple(float(x) for x in np.abs(e[:, :6]).max(axis=0)),
            joint_error_rms_rad=tuple(float(x) for x in np.sqrt((e[:, :6] ** 2).mean(axis=0))),
            actuator_error_max_mm=float(1e3 * np.abs(e[:, 6]).max()),
            actuator_error_rms_mm=float(1e3 * np.sqrt((e[:, 6] ** 2).mean())),
            tip_error_max_mm=float(tip_err_mm.max()),
            tip_error_rms_mm=float(np.sqrt((tip_err_mm**2).mean())),
            wall_s=time.perf_counter() - t_it,
        )
        reason = div.check(rec)
        if reason is None and not np.all(np.isfinite(u)):
            reason = "non_finite"
        if reason is not None:
            raise DivergenceError(
                f"learning diverged at iteration {k} ({reason.replace('_', ' ')})",
                history=[r.to_dict() for r in records] + [rec.to_dict()],
                reason=reason,
                iteration=k,
            )
        records.append(rec)
        q_last, v_last = q.copy(), v.copy()
        if on_iteration is not None:
            on_iteration(rec)
        if (
            tolerance_mm is not None
            and rec.tip_error_max_mm <= tolerance_mm
            and rec.actuator_error_max_mm <= tolerance_mm
        ):
            stop_reason = "tolerance"
            break
    if q_last is None or v_last is None:  # pragma: no cover - iterations >= 1 ran
        raise InvalidInputError("no iteration ran")
    return LearningResult(
        records=tuple(records),
        t=_ro(t),
        q=_ro(q_last),
        v=_ro(v_last),
        u_applied=_ro(u_applied),
        u_next=_ro(u),
        q_d=_ro(q_d),
        gains=g,
        plant_config=the_plant.config,
        stop_reason=stop_reason,
        wall_s=time.perf_counter() - t_start,
    )


def reference_iteration(
    plant: Plant, plan: Trajectory, u: np.ndarray, gains: Gains
) -> tuple[np.ndarray, np.ndarray]:
    """One iteration with the step-wise controller and plant (slow; for checking the loop).

    Returns:
        ``(q, v)``, each shape (N, 7).
    """
    from ppsr_core.control.controllers import DualChannelController

    t, q_d, qd_d, qdd_d, _, _ = _check_plan(plan)
    n = t.shape[0]
    ctrl = DualChannelController(plant.ctrl_model)
    tau_d = plant.disturbance(t, q_d)
    q, v = q_d[0].copy(), qd_d[0].copy()
    qs, vs = np.empty((n, 7)), np.empty((n, 7))
    qs[0], vs[0] = q, v
    for i in range(n - 1):
        tau = ctrl.command(q, v, q_d[i], qd_d[i], qdd_d[i], u[i], gains)
        q, v, _ = plant.step(q, v, tau, tau_d[i])
        qs[i + 1], vs[i + 1] = q, v
    return qs, vs


__all__: Sequence[str] = (
    "CHECK_EVERY",
    "DivergenceGuard",
    "IterationRecord",
    "LearningResult",
    "Trajectory",
    "ilc_update",
    "learn",
    "reference_iteration",
)
