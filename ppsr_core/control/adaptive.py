"""The respiration-adaptive synchronizer (issue 9; design in ``docs/adaptive_sync.md``).

The paper's synchronizer (:class:`~ppsr_core.control.synchronizer.Synchronizer`) starts one
clock at a wave peak and then runs the learned paths for n T seconds whatever the patient
does; n T ahead is unpredictable on real breathing. This one never looks further ahead than
the sensor and control latency, and inserts where breathing is most reproducible:

* **Breathing state, causally.** :class:`BreathingStateEstimator` fits the laser's newest
  samples (a local line over ``fit_window_s``, and a cardiac-cancelling moving average when
  the plan has a heartbeat) and extrapolates across the sensor latency. The laser measures
  the skin marker M2 along its motion direction in the registered frame (0 = the expiration
  CT scan), so ``s = height / travel`` is the breathing state of the two CT scans: 0 at the
  expiration scan, 1 at the inhalation scan, beyond 1 on a deep breath. Drift of the
  end-exhale level is a drift of ``s`` itself and is followed the same way.
* **Paths indexed by breathing state, not by time.** The learned paths P' (arm) and D'
  (depth) are the plan's, which are functions of the breathing state: the guide on
  ``M2(s)`` aimed at ``focus(s)``, the depth ``standoff + |focus(s) - M2(s)|``. The arm path
  is tabulated over ``s`` by the same guide IK the plan uses and fitted with a C2 cubic
  (:class:`~ppsr_core.control.synchronizer.CubicPath`, the paper's 3rd-order fitting and
  interpolation) and the ILC's learned feed-forward is re-indexed by ``s`` on the exhalation
  and inhalation branches of one planned cycle. A change of rhythm or depth is then a
  change of the index, not an error.
* **Cycle by cycle.** Inhalation peaks (the laser's online ``PeakDetector``, as in the paper)
  delimit breaths; each has a period, a depth and an end-exhale level. The first
  ``calibration_breaths`` measure the patient (the plan's period is not used); then every
  peak is judged: a breath whose period, depth and end-exhale level are within tolerance of
  the recent median is *normal* and triggers; a sigh, a pause or a skipped breath does not.
* **An insertion timed to end in the end-exhale dwell.** Each breath also measures the time
  from its peak to the middle of the end-exhale dwell that follows. After a normal peak and the
  delay module's least wait (``min_delay_fraction`` of the measured period: the z^-k of the
  paper), the needle starts so that the insertion, settling included, ends at the predicted
  middle of this exhale's dwell (before any dwell is measured: once the state is down to
  ``gate_fraction`` of the breath's depth), and advances evenly (``insertion_speed_m_s``);
  while it advances it follows the tissue (depth and guide from the live state). Once the tip
  is through the skin, an early breath (the state above ``pause_fraction``) or an unreliable
  estimate (dropout) pauses the advance: the needle holds its place in the tissue and resumes
  when the state is back.
* **It may wait, and says so.** No normal breath for ``max_wait_s`` after arming: the run
  ends ``deferred`` with the needle never moved.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ppsr_core import validation
from ppsr_core.control.synchronizer import CubicPath, SyncConfig, _blend
from ppsr_core.errors import InvalidInputError, UnreachableError
from ppsr_core.planning.profile import InsertionRamp

#: Sub-states of the adaptive synchronizer, in the order a run goes through them.
SYNC_STATES: tuple[str, ...] = (
    "calibrating",
    "waiting_normal_breath",
    "gate_armed",
    "inserting",
    "paused",
    "holding",
    "done",
    "deferred",
)


@dataclass(frozen=True)
class AdaptiveConfig:
    """Rules of the adaptive synchronizer (module docstring); every field is validated.

    Attributes:
        calibration_breaths: Inhalation peaks observed before arming (>= 2: one period).
        fit_window_s: Window of the local line fit of the laser samples [s].
        lead_s: Extra prediction horizon beyond the sensor latency (control delay) [s].
        gate_fraction: The needle may start once the state is within this fraction of the
            breath's depth above its end-exhale level, on the way down.
        pause_fraction: The advance pauses while the state is above this fraction (once the
            tip is through the skin).
        start_fraction: The needle does not start while the state is above this fraction
            (its first ``standoff_m`` are outside the body).
        insertion_speed_m_s: Cruise speed of the carriage during the insertion [m/s].
        insertion_blend_s: Smooth start and end of the insertion ramp [s].
        period_tolerance: A normal breath's period is within this fraction of the median.
        depth_tolerance: A normal breath's depth is within this fraction of the median.
        level_tolerance: A normal breath's end-exhale level is within this fraction of the
            median depth from the recent end-exhale level.
        min_delay_fraction: No advance before trigger + this fraction of the measured period
            (the delay module's least wait).
        gate_timeout_fraction: A trigger whose gate has not opened after this many measured
            periods is dropped (the next normal breath re-arms).
        max_wait_s: Deferred when no insertion has started this long after arming [s].
        max_calibration_s: Fault (``no_trigger``) when calibration has not ended by then [s].
        track_blend_s: Blend from the initial pose onto the state-indexed arm path [s].
        reliable_gap_s: The state estimate is unreliable (the advance pauses, the gate stays
            shut) once the newest valid laser sample is older than this [s].
        settle_s: After the ramp, the carriage settles this long at full depth before the
            insertion counts as ended (the tip at its final place) [s].
        history: Breaths the medians are taken over.
        s_range: Breathing states the arm path is tabulated over (clamped beyond).
        s_step: Step of that table.
    """

    calibration_breaths: int = 3
    fit_window_s: float = 0.2
    lead_s: float = 0.002
    gate_fraction: float = 0.3
    pause_fraction: float = 0.45
    start_fraction: float = 0.75
    insertion_speed_m_s: float = 0.14
    insertion_blend_s: float = 0.12
    period_tolerance: float = 0.3
    depth_tolerance: float = 0.3
    level_tolerance: float = 0.2
    min_delay_fraction: float = 0.15
    gate_timeout_fraction: float = 0.9
    max_wait_s: float = 60.0
    max_calibration_s: float = 60.0
    track_blend_s: float = 1.0
    reliable_gap_s: float = 0.1
    settle_s: float = 0.2
    history: int = 8
    s_range: tuple[float, float] = (-0.6, 3.2)
    s_step: float = 0.02

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(
            self,
            "calibration_breaths",
            validation.integer("calibration_breaths", self.calibration_breaths, ge=2, le=20),
        )
        set_(self, "history", validation.integer("history", self.history, ge=2, le=100))
        for name, lo, hi in (
            ("fit_window_s", 0.03, 2.0),
            ("lead_s", 0.0, 0.5),
            ("gate_fraction", 0.01, 0.9),
            ("pause_fraction", 0.02, 2.0),
            ("start_fraction", 0.02, 2.0),
            ("insertion_speed_m_s", 1e-3, 1.0),
            ("insertion_blend_s", 0.0, 2.0),
            ("period_tolerance", 0.01, 1.0),
            ("depth_tolerance", 0.01, 1.0),
            ("level_tolerance", 0.01, 1.0),
            ("min_delay_fraction", 0.0, 1.0),
            ("gate_timeout_fraction", 0.1, 5.0),
            ("max_wait_s", 0.1, 3600.0),
            ("max_calibration_s", 1.0, 3600.0),
            ("track_blend_s", 0.0, 10.0),
            ("reliable_gap_s", 0.01, 5.0),
            ("settle_s", 0.0, 5.0),
            ("s_step", 1e-3, 0.5),
        ):
            set_(self, name, validation.real(name, getattr(self, name), ge=lo, le=hi))
        if self.pause_fraction <= self.gate_fraction:
            raise InvalidInputError(
                "pause_fraction must exceed gate_fraction",
                field="pause_fraction",
                gate_fraction=self.gate_fraction,
                pause_fraction=self.pause_fraction,
            )
        try:
            lo, hi = (float(v) for v in self.s_range)
        except (TypeError, ValueError):
            raise InvalidInputError("s_range must be two numbers", field="s_range") from None
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= 0.0 and hi >= 1.0):
            raise InvalidInputError(
                "s_range must be finite and cover [0, 1]", field="s_range", s_range=[lo, hi]
            )
        set_(self, "s_range", (lo, hi))


class BreathingStateEstimator:
    """Causal estimate of the skin-marker height from the laser's samples.

    Without a heartbeat: a least-squares line through the valid samples of the last
    ``fit_window_s``. With one (the plan models it, so its rate is known): a least-squares fit
    over one cardiac period of a quadratic (breathing) plus the first ``harmonics`` harmonics
    of the heart rate (the cardiac ripple), which separates the two: the breathing part is the
    breathing state, the cardiac part tells where in its beat the heart is. Both are
    extrapolated across the sensor latency to the instant asked for.

    Args:
        sensor_latency_s: The laser's latency [s] (a reading at t is the skin at t - latency).
        fit_window_s: Window of the line fit without heartbeat [s].
        cardiac_period_s: The heart's period [s], or None.
        harmonics: Cardiac harmonics fitted.
        max_gap_s: A gap in valid samples longer than this restarts the fit [s].
        reliable_gap_s: The estimate is unreliable once the newest valid sample is older [s].
        max_horizon_s: Longest extrapolation; beyond it the estimate holds [s].
    """

    def __init__(
        self,
        *,
        sensor_latency_s: float,
        fit_window_s: float = 0.2,
        cardiac_period_s: float | None = None,
        harmonics: int = 2,
        max_gap_s: float = 0.5,
        reliable_gap_s: float = 0.1,
        max_horizon_s: float = 0.25,
    ) -> None:
        self.latency_s = validation.real("sensor_latency_s", sensor_latency_s, ge=0.0)
        self.fit_window_s = validation.real("fit_window_s", fit_window_s, gt=0.0)
        self.cardiac_period_s = (
            None
            if cardiac_period_s is None
            else validation.real("cardiac_period_s", cardiac_period_s, gt=0.0, le=5.0)
        )
        self.harmonics = validation.integer("harmonics", harmonics, ge=1, le=5)
        self.max_gap_s = validation.real("max_gap_s", max_gap_s, gt=0.0)
        self.reliable_gap_s = validation.real("reliable_gap_s", reliable_gap_s, gt=0.0)
        self.max_horizon_s = validation.real("max_horizon_s", max_horizon_s, ge=0.0)
        self._keep_s = max(self.fit_window_s, self.cardiac_period_s or 0.0)
        # the kept samples, rows (t, value) of _samples[_lo:_hi] in arrival order: a window
        # slid along one array (no conversion per sample), compacted when it reaches the end
        self._samples = np.empty((256, 2))
        self._lo = self._hi = 0
        self._last_valid_t: float | None = None
        # the harmonics' angular rates k w [rad/s], k = 1 .. harmonics (none without a heart)
        self._rates = (
            ()
            if self.cardiac_period_s is None
            else tuple(
                k * 2.0 * math.pi / self.cardiac_period_s for k in range(1, self.harmonics + 1)
            )
        )
        # (t_ref, breathing coefficients (c0, c1, c2), cardiac (sine, cosine) coefficients
        # per harmonic or None), as floats: estimate() runs at every control step
        self._fit: (
            tuple[float, tuple[float, float, float], tuple[tuple[float, float], ...] | None] | None
        ) = None

    def update(self, t: float, value: float, valid: bool) -> None:
        """Take one laser sample (reading time ``t`` [s], ``value`` [m], ``valid``)."""
        if not valid:
            return
        if self._last_valid_t is not None and t - self._last_valid_t > self.max_gap_s:
            self._lo = self._hi = 0  # a long dropout: what came before no longer describes now
        self._append(t, value)
        self._last_valid_t = t
        samples, cut = self._samples, t - self._keep_s - 1e-9
        while self._lo < self._hi and samples[self._lo, 0] < cut:
            self._lo += 1
        arr = samples[self._lo : self._hi]
        ts, vs = arr[:, 0] - t, arr[:, 1]
        period = self.cardiac_period_s
        h = self.harmonics
        if period is not None and ts[0] <= -0.95 * period and ts.size >= 4 * h + 6:
            basis = np.empty((ts.size, 3 + 2 * h))  # 1, t, t^2, sin k w t, cos k w t
            basis[:, 0] = 1.0
            basis[:, 1] = ts
            np.multiply(ts, ts, out=basis[:, 2])
            phase = np.multiply.outer(ts, self._rates)
            np.sin(phase, out=basis[:, 3 : 3 + h])
            np.cos(phase, out=basis[:, 3 + h :])
            coef = np.linalg.lstsq(basis, vs, rcond=None)[0].tolist()
            self._fit = (
                t - self.latency_s,
                (coef[0], coef[1], coef[2]),
                tuple(zip(coef[3 : 3 + h], coef[3 + h :], strict=True)),
            )
            return
        recent = ts >= -self.fit_window_s - 1e-9
        line = _line_at_zero(ts[recent], vs[recent])
        self._fit = None if line is None else (t - self.latency_s, (line[0], line[1], 0.0), None)

    def _append(self, t: float, value: float) -> None:
        if self._hi == self._samples.shape[0]:  # at the end: slide the window to the front
            n = self._hi - self._lo
            bigger = np.empty((2 * self._samples.shape[0], 2)) if 2 * n > self._hi else None
            target = self._samples if bigger is None else bigger
            target[:n] = self._samples[self._lo : self._hi]
            self._samples, self._lo, self._hi = target, 0, n
        self._samples[self._hi, 0] = t
        self._samples[self._hi, 1] = value
        self._hi += 1

    def reliable(self, t: float) -> bool:
        """True when a fit exists and the newest valid sample is recent enough."""
        return (
            self._fit is not None
            and self._last_valid_t is not None
            and t - self._last_valid_t <= min(self.reliable_gap_s, self.max_gap_s)
        )

    def estimate(self, t: float) -> tuple[float, float, float, float, float] | None:
        """The skin height at ``t``, or None: ``(fast, slow, fast rate, slow rate, cardiac)``.

        ``slow`` is the breathing part [m] and ``slow rate`` its rate [m/s]; ``fast`` adds the
        cardiac part ``cardiac`` [m] (its rate to ``fast rate``)."""
        if self._fit is None:
            return None
        t_ref, (c0, c1, c2), h = self._fit
        # the fit's time axis is 0 at the newest reading, i.e. the skin at t_ref
        x = min(max(t - t_ref, 0.0), self.max_horizon_s)
        slow = c0 + x * (c1 + x * c2)
        slow_rate = c1 + 2.0 * x * c2
        cardiac = cardiac_rate = 0.0
        if h is not None:
            # scalar sums over a few harmonics: numpy's per-call cost would be most of it
            for kw, (a, b) in zip(self._rates, h, strict=True):
                sin, cos = math.sin(kw * x), math.cos(kw * x)
                cardiac += a * sin + b * cos
                cardiac_rate += kw * (a * cos - b * sin)
        return slow + cardiac, slow, slow_rate + cardiac_rate, slow_rate, cardiac


def _line_at_zero(t: np.ndarray, v: np.ndarray) -> tuple[float, float] | None:
    """Least-squares line through (t, v): (its value at t = 0, its slope), or None (< 3)."""
    if t.size < 3:
        return None
    tm = float(t.mean())
    dt = t - tm
    den = float(dt @ dt)
    if den <= 0.0:
        return None
    slope = float(dt @ (v - v.mean())) / den
    return float(v.mean()) - slope * tm, slope


@dataclass(frozen=True)
class Breath:
    """One breath as the laser saw it (ends at its inhalation peak).

    Attributes:
        peak_s: Inhalation peak [s]; ``period_s`` since the previous peak [s] (None first).
        peak_m: Height at the peak [m]; ``trough_m`` the end-exhale level before it [m].
        exhale_s: From the previous peak to the middle of the end-exhale dwell before this
            peak (where the height is within 10 % of the depth of its minimum) [s], or None.
    """

    peak_s: float
    period_s: float | None
    peak_m: float
    trough_m: float
    exhale_s: float | None = None

    @property
    def depth_m(self) -> float:
        """Peak minus end-exhale level [m]."""
        return self.peak_m - self.trough_m


class StateIndexedPaths:
    """The plan's paths as functions of the breathing state s (module docstring).

    Args:
        plan: The ``planning.Plan``.
        robot: A ``PPSRRobot`` (the guide IK).
        learned: The ``LearningResult`` (its feed-forward is re-indexed), or None.
        s_range, s_step: The table's states.

    Attributes:
        arm: CubicPath over s of the arm joints (6) and the skin-to-focus distance D (1).
        u_exhale, u_inhale: CubicPath over s of the learned feed-forward (7) on each branch.
        s_lo, s_hi: The reachable tabulated range of s.
    """

    def __init__(
        self,
        plan: Any,
        robot: Any,
        learned: Any = None,
        *,
        s_range: tuple[float, float] = (-0.6, 3.2),
        s_step: float = 0.02,
    ) -> None:
        pts = plan.spec.points
        self.m2_exp = np.asarray(pts.skin_marker_expiration, dtype=float)
        self.m2_travel = np.asarray(pts.skin_marker_displacement, dtype=float)
        self.focus_exp = np.asarray(pts.focus_expiration, dtype=float)
        self.focus_travel = np.asarray(pts.focus_displacement, dtype=float)
        self.travel_m = float(np.linalg.norm(self.m2_travel))
        self._axis_exp = self.focus_exp - self.m2_exp  # focus(s) - m2(s) = exp + s travel
        self._axis_travel = self.focus_travel - self.m2_travel
        self.skin_dir = self.m2_travel / self.travel_m
        standoff = float(plan.spec.standoff_m)
        # IK outward from s = 0 (the expiration pose) in both directions, warm-started, so
        # the table stays on the plan's branch; stop at the first unreachable state.
        q_start = np.asarray(plan.q_d[0], dtype=float).copy()
        q_start[6] = 0.0
        lo, hi = s_range
        n_lo = int(round(-lo / s_step))
        n_hi = int(round(hi / s_step))
        rows: dict[int, np.ndarray] = {}
        q0 = robot.solve_guide_ik(self.m2(0.0), self.focus(0.0), standoff, q_start)
        rows[0] = q0
        for sign, count in ((1, n_hi), (-1, n_lo)):
            q = q0
            for i in range(1, count + 1):
                s = sign * i * s_step
                try:
                    q = robot.solve_guide_ik(self.m2(s), self.focus(s), standoff, q)
                except UnreachableError:
                    break
                rows[sign * i] = q
        keys = sorted(rows)
        if keys[0] > -4 or keys[-1] * s_step < 1.0:
            raise UnreachableError(
                "the guide cannot follow the breathing between the two CT states",
                reason="breathing_range",
                s_reachable=[keys[0] * s_step, keys[-1] * s_step],
            )
        s_grid = np.array(keys, dtype=float) * s_step
        q_tab = np.array([rows[k][:6] for k in keys])
        d_tab = np.linalg.norm(self.focus(s_grid) - self.m2(s_grid), axis=1)
        self.s_lo, self.s_hi = float(s_grid[0]), float(s_grid[-1])
        self.arm = CubicPath(s_grid, np.hstack([q_tab, d_tab[:, None]]))
        self.u_exhale, self.u_inhale = self._feedforward(plan, learned, s_grid)
        # the plan's heartbeat model: what the laser's cardiac ripple says of the focus
        self._cardiac_gain: np.ndarray | None = None
        phys = plan.spec.physiology()
        if phys.heartbeat is not None:
            hb_dir = np.asarray(phys.heartbeat_direction, dtype=float)
            seen = float(phys.skin_heartbeat_fraction) * float(hb_dir @ self.skin_dir)
            if abs(seen) > 0.05:  # else the laser hardly sees the heart: no correction
                rel = 1.0 - float(phys.skin_heartbeat_fraction)  # focus minus skin motion
                self._cardiac_gain = rel * hb_dir / seen

    def cardiac_depth_gain(self, s: float) -> float:
        """Skin-to-focus depth change per metre of the laser's cardiac ripple at breathing
        state s (0 when the plan has no heartbeat the laser sees): the heartbeat model's
        focus motion along the needle axis ``focus(s) - M2(s)``."""
        if self._cardiac_gain is None:
            return 0.0
        # the axis is linear in s (both points move on their CT scans' lines)
        axis = self._axis_exp + s * self._axis_travel
        return float(self._cardiac_gain @ axis) / math.sqrt(float(axis @ axis))

    def m2(self, s: Any) -> np.ndarray:
        """M2 at breathing state s (the CT scans' line): shape s.shape + (3,) [m]."""
        return self.m2_exp + np.asarray(s, dtype=float)[..., None] * self.m2_travel

    def focus(self, s: Any) -> np.ndarray:
        """The focus at breathing state s: shape s.shape + (3,) [m]."""
        return self.focus_exp + np.asarray(s, dtype=float)[..., None] * self.focus_travel

    @staticmethod
    def _feedforward(plan: Any, learned: Any, s_grid: np.ndarray) -> tuple[CubicPath, CubicPath]:
        """The learned feed-forward over one planned cycle, re-indexed by s per branch."""
        zeros = CubicPath(s_grid, np.zeros((s_grid.size, 7)))
        if learned is None:
            return zeros, zeros
        spec = plan.spec
        t = np.asarray(learned.t, dtype=float)
        u = np.asarray(learned.u_next, dtype=float)
        period = float(spec.period_s)
        one = t <= period + 1e-9  # t_plan = 0 is end of inhalation, T/2 end of expiration
        s_plan = np.asarray(spec.physiology().breathing.fraction(t[one] + spec.t_phys_offset_s))
        t1, u1 = t[one], u[one]
        out = []
        for branch in (t1 <= 0.5 * period, t1 >= 0.5 * period):  # exhale, inhale
            s_b, u_b = s_plan[branch], u1[branch]
            order = np.argsort(s_b, kind="stable")
            s_b, u_b = s_b[order], u_b[order]
            s_b, first = np.unique(s_b, return_index=True)
            u_b = u_b[first]
            if s_b.size < 2:
                out.append(zeros)
                continue
            cols = [np.interp(s_grid, s_b, u_b[:, j]) for j in range(7)]
            out.append(CubicPath(s_grid, np.stack(cols, axis=1)))
        return out[0], out[1]

    def at(self, s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(arm joints + D, d/ds, d2/ds2) at s clamped to the table, shape (7,) each."""
        return self.arm.at(min(max(s, self.s_lo), self.s_hi))


class AdaptiveSynchronizer:
    """Both channels' references from the live breathing state (module docstring).

    Same interface as :class:`~ppsr_core.control.synchronizer.Synchronizer`, which
    ``PunctureRun`` drives: ``on_sample`` / ``on_peak`` with the laser's samples and peaks,
    ``advance`` once per step (the trigger and the deferral), ``reference`` for the
    references, ``insertion_complete`` / ``hold_complete`` / ``needle_allowed`` for the
    workphase machine.

    Args:
        plan: The ``planning.Plan``.
        robot: A ``PPSRRobot`` (the guide IK of the state table).
        learned: The ``LearningResult`` of phase 1, or None.
        sync: The common timing rules (``control_rate_hz``).
        config: The adaptive rules.
        sensor_latency_s: The laser's latency [s].
        max_gap_s: Dropout tolerance of the estimate [s].
    """

    kind = "adaptive"

    def __init__(
        self,
        plan: Any,
        robot: Any,
        learned: Any = None,
        sync: SyncConfig | None = None,
        config: AdaptiveConfig | None = None,
        *,
        sensor_latency_s: float = 0.0,
        max_gap_s: float = 0.5,
    ) -> None:
        self.config = config or AdaptiveConfig()
        self.sync_config = sync or SyncConfig()
        c = self.config
        spec = plan.spec
        self.plan = plan
        rate = float(
            spec.control_rate_hz
            if self.sync_config.control_rate_hz is None
            else self.sync_config.control_rate_hz
        )
        self.dt_s = 1.0 / rate
        self.time_warp = 1.0
        self.period_s = float(spec.period_s)  # the plan's; the patient's is measured
        self.duration_s = float(spec.duration_s)
        self.standoff_m = float(spec.standoff_m)
        self.paths = StateIndexedPaths(plan, robot, learned, s_range=c.s_range, s_step=c.s_step)
        heartbeat = spec.heartbeat
        self.estimator = BreathingStateEstimator(
            sensor_latency_s=sensor_latency_s,
            fit_window_s=c.fit_window_s,
            cardiac_period_s=None if heartbeat is None else 60.0 / float(heartbeat.rate_bpm),
            max_gap_s=max_gap_s,
            reliable_gap_s=c.reliable_gap_s,
        )
        self._u_time = (
            None
            if learned is None
            else CubicPath(np.asarray(learned.t), np.asarray(learned.u_next, dtype=float))
        )
        q_start = self.paths.at(1.0)[0]  # the plan starts at end of inhalation (s = 1)
        self.q_hold = q_start[:6].copy()
        self._u_hold = self.paths.u_exhale.at(1.0)[0]
        # breaths and the gate
        self.breaths: list[Breath] = []
        self._seg_min = math.inf
        self._seg_max = -math.inf
        self._seg: list[tuple[float, float]] = []  # (t, breathing height) since the last peak
        self.state = "calibrating"
        self.armed_s: float | None = None
        self.trigger_s: float | None = None
        self.lock_peak_s: float | None = None
        self.delay_s = 0.0
        self.insertion_start_s: float | None = None
        self._trigger_accept_s: float | None = None
        self._gate_level_m = 0.0
        self._gate_depth_m = 0.0
        self._tau = 0.0  # active insertion time (pauses excluded) [s]
        self._reach_s_m = 0.0  # skin-to-focus depth when the insertion started [m]
        self._ramp: InsertionRamp | None = None
        self.insertion_end_s: float | None = None
        self._hold_start_s: float | None = None
        self._track_start_s: float | None = None
        self._last_t = 0.0
        self.pauses = 0
        self.rejected_breaths = 0
        self._s_now: float | None = None

    # --- the laser ------------------------------------------------------------------------

    def on_sample(self, t: float, value: float, valid: bool) -> None:
        """Feed one laser sample (reading time [s], value [m], valid)."""
        self.estimator.update(t, value, valid)
        est = self.estimator.estimate(t)
        if est is not None:
            self._seg_min = min(self._seg_min, est[1])
            self._seg_max = max(self._seg_max, est[1])
            if len(self._seg) < 100_000:
                self._seg.append((t - self.estimator.latency_s, est[1]))

    def on_peak(self, peak_s: float, now_s: float) -> str | None:
        """Take a confirmed inhalation peak; returns the sub-state it leads to, or None."""
        prev = self.breaths[-1].peak_s if self.breaths else None
        dwell = self._dwell_centre_s()
        breath = Breath(
            peak_s=float(peak_s),
            period_s=None if prev is None else float(peak_s) - prev,
            peak_m=self._seg_max,
            trough_m=self._seg_min,
            exhale_s=None if (prev is None or dwell is None or dwell <= prev) else dwell - prev,
        )
        est = self.estimator.estimate(now_s)
        # the next breath's segment starts now (on the way down from this peak)
        self._seg_min = self._seg_max = est[1] if est is not None else -math.inf
        self._seg = []
        if not (math.isfinite(breath.peak_m) and math.isfinite(breath.trough_m)):
            return None
        self.breaths.append(breath)
        if self.state == "calibrating":
            if len(self.breaths) >= self.config.calibration_breaths:
                self.state = "waiting_normal_breath"
                self.armed_s = now_s
            return self.state
        if self.state in ("waiting_normal_breath", "gate_armed"):
            if self.is_normal(breath):
                self.state = "gate_armed"
                self.trigger_s = self.lock_peak_s = breath.peak_s
                self._trigger_accept_s = now_s
                self._gate_level_m = self.end_exhale_level_m()
                self._gate_depth_m = breath.depth_m
                self.delay_s = self.config.min_delay_fraction * self.period_estimate_s()
            else:
                self.rejected_breaths += 1
                self.state = "waiting_normal_breath"
                self.trigger_s = None
            return self.state
        return None

    def _dwell_centre_s(self) -> float | None:
        """Middle of the end-exhale dwell of the segment since the last peak [s], or None."""
        if len(self._seg) < 3 or not math.isfinite(self._seg_max - self._seg_min):
            return None
        seg = np.asarray(self._seg)
        h = seg[:, 1]
        i = int(np.argmin(h))
        low = h <= h[i] + 0.1 * (self._seg_max - self._seg_min)
        lo = i
        while lo > 0 and low[lo - 1]:
            lo -= 1
        hi = i
        while hi < h.size - 1 and low[hi + 1]:
            hi += 1
        return 0.5 * float(seg[lo, 0] + seg[hi, 0])

    def exhale_estimate_s(self) -> float | None:
        """Median time from a peak to the middle of the following end-exhale dwell [s]."""
        values = [b.exhale_s for b in self._recent() if b.exhale_s is not None]
        return float(np.median(values)) if values else None

    # --- the patient's statistics ---------------------------------------------------------

    def _recent(self, n: int | None = None) -> list[Breath]:
        return self.breaths[-(n or self.config.history) :]

    def period_estimate_s(self) -> float:
        """Median period of the recent breaths (the plan's before two peaks) [s]."""
        periods = [b.period_s for b in self._recent() if b.period_s is not None]
        return float(np.median(periods)) if periods else self.period_s

    def depth_estimate_m(self) -> float:
        """Median depth of the recent breaths [m] (the plan's travel before any)."""
        depths = [b.depth_m for b in self._recent()]
        return float(np.median(depths)) if depths else self.paths.travel_m

    def end_exhale_level_m(self) -> float:
        """The end-exhale level now: the latest breaths' troughs (follows the drift) [m]."""
        troughs = [b.trough_m for b in self._recent(3)]
        return float(np.median(troughs)) if troughs else 0.0

    def is_normal(self, breath: Breath) -> bool:
        """A breath within tolerance of the recent median (period, depth, end-exhale level)."""
        c = self.config
        history = self.breaths[:-1][-c.history :]
        periods = [b.period_s for b in history if b.period_s is not None]
        if breath.period_s is None or len(periods) < 1:
            return False
        med_p = float(np.median(periods))
        med_d = float(np.median([b.depth_m for b in history]))
        level = float(np.median([b.trough_m for b in history[-3:]]))
        return (
            abs(breath.period_s / med_p - 1.0) <= c.period_tolerance
            and med_d > 0.0
            and abs(breath.depth_m / med_d - 1.0) <= c.depth_tolerance
            and abs(breath.trough_m - level) <= c.level_tolerance * med_d
        )

    # --- the clock ------------------------------------------------------------------------

    def t_robot(self, t: float) -> float | None:
        """Time since the trigger (the normal peak the insertion follows), or None [s]."""
        return None if self.trigger_s is None else t - self.trigger_s

    @property
    def needle_start_s(self) -> float | None:
        """When the needle started to advance [s], or None."""
        return self.insertion_start_s

    def breathing_fraction(self, t: float) -> float | None:
        """The estimated breathing state s at t (0 expiration scan, 1 inhalation scan)."""
        est = self.estimator.estimate(t)
        return None if est is None else est[1] / self.paths.travel_m

    def _relative(self, slow_m: float) -> float:
        """Height above the breath's end-exhale level, in breath depths."""
        depth = self._gate_depth_m if self._gate_depth_m > 0 else self.depth_estimate_m()
        return (slow_m - self._gate_level_m) / max(depth, 1e-6)

    def advance(self, t: float) -> str | None:
        """Once per step: ``"triggered"`` when the needle starts, ``"deferred"``, or None."""
        c = self.config
        self._last_t = t
        if self.state in ("inserting", "paused"):
            self._advance_insertion(t)
            return None
        if self.state == "gate_armed" and self.trigger_s is not None:
            est = self.estimator.estimate(t)
            period = self.period_estimate_s()
            exhale = self.exhale_estimate_s() or 0.5 * period
            if t - self.trigger_s > exhale + c.gate_timeout_fraction * 0.5 * period:
                self.state = "waiting_normal_breath"  # this exhale never reached the gate
                self.trigger_s = None
            elif (
                est is not None
                and self.estimator.reliable(t)
                and t >= self.trigger_s + self.delay_s
                and self._gate_open(t, est)
                and est[3] <= 0.25 * self._gate_depth_m / period
            ):
                self._start_insertion(t, est)
                return "triggered"
        if (
            self.state in ("waiting_normal_breath", "gate_armed")
            and self.armed_s is not None
            and t - self.armed_s > c.max_wait_s
        ):
            self.state = "deferred"
            return "deferred"
        return None

    def _insertion_length_s(self, s: float) -> float:
        """Length of the insertion ramp from state s, settling included [s]."""
        c = self.config
        reach = self.standoff_m + float(self.paths.at(s)[0][6])
        return reach / c.insertion_speed_m_s + c.insertion_blend_s + c.settle_s

    def _gate_open(self, t: float, est: tuple[float, ...]) -> bool:
        """The moment to start: the insertion (settling included) then ends at the predicted
        middle of this exhale's end-exhale dwell; without that prediction yet, once the
        state is down to ``gate_fraction``. Never above ``pause_fraction``."""
        rel = self._relative(est[1])
        exhale = self.exhale_estimate_s()
        if self.trigger_s is None or rel > self.config.start_fraction:
            return False
        if exhale is None:
            return rel <= self.config.gate_fraction
        length = self._insertion_length_s(est[1] / self.paths.travel_m)
        return t >= self.trigger_s + exhale - length

    def calibration_timed_out(self, t: float) -> bool:
        """True while still calibrating past ``max_calibration_s``."""
        return self.state == "calibrating" and t > self.config.max_calibration_s

    def _start_insertion(self, t: float, est: tuple[float, ...]) -> None:
        c = self.config
        s = est[1] / self.paths.travel_m
        length = self._insertion_length_s(s) - c.settle_s
        self._ramp = InsertionRamp(0.0, length, min(c.insertion_blend_s, 0.5 * length))
        self.insertion_start_s = t
        self._reach_s_m = float(self.paths.at(s)[0][6])
        self.state = "inserting"
        self._tau = 0.0

    def _advance_insertion(self, t: float) -> None:
        c = self.config
        est = self.estimator.estimate(t)
        ok = est is not None and self.estimator.reliable(t)
        outside = self._sigma()[0] * (self.standoff_m + self._reach_s_m) < self.standoff_m
        if ok and (outside or self._relative(est[1]) <= c.pause_fraction):
            if self.state == "paused":
                self.state = "inserting"
            self._tau += self.dt_s
        elif self.state == "inserting":
            self.state = "paused"
            self.pauses += 1

    def insertion_complete(self, t: float) -> bool:
        """True once the insertion ramp is through (the tip at the focus)."""
        if self._ramp is None or self._tau < self._ramp.end_s + self.config.settle_s:
            return False
        if self.insertion_end_s is None:
            self.insertion_end_s = t
            self._hold_start_s = t
            self.state = "holding"
        return True

    def hold_complete(self, t: float, hold_s: float) -> bool:
        """True once ``hold_s`` has passed since the insertion ended."""
        if self._hold_start_s is not None and t >= self._hold_start_s + hold_s:
            self.state = "done"
            return True
        return False

    def needle_allowed(self, t: float) -> bool:
        """The interlock: the needle may be out only after the gate opened (past the delay)."""
        return (
            self.insertion_start_s is not None
            and self.trigger_s is not None
            and self.insertion_start_s >= self.trigger_s + self.delay_s - 1e-9
        )

    # --- references -----------------------------------------------------------------------

    def _sigma(self) -> tuple[float, float, float]:
        if self._ramp is None:
            return 0.0, 0.0, 0.0
        if self.state == "holding":
            return 1.0, 0.0, 0.0
        s, sd, sdd = self._ramp.evaluate(np.array([self._tau]))
        if self.state == "paused":
            return float(s[0]), 0.0, 0.0
        return float(s[0]), float(sd[0]), float(sdd[0])

    def reference(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """References of both channels and the feed-forward at t, each shape (7,)."""
        q, v, a, u = np.empty(7), np.zeros(7), np.zeros(7), np.empty(7)
        est = self.estimator.estimate(t + self.config.lead_s)
        if est is None:
            q[:6] = self.q_hold
            q[6] = 0.0
            u[:] = self._u_hold  # the learned force holds the carriage against gravity
            self._s_now = None
            return q, v, a, u
        fast, slow, rate, slow_rate, cardiac = est
        travel = self.paths.travel_m
        s_fast, s_slow, s_dot = fast / travel, slow / travel, rate / travel
        s_slow_dot = slow_rate / travel
        self._s_now = s_slow
        pa, pa_d, pa_dd = self.paths.at(s_fast)
        q[:6] = pa[:6]
        v[:6] = pa_d[:6] * s_dot
        a[:6] = pa_dd[:6] * s_dot * s_dot
        tr = self.t_robot(t)
        if tr is not None and self._u_time is not None and tr <= self._u_time.t1:
            # from the trigger on, the learned feed-forward on the clock it was learned on:
            # what repeats with the task (the disturbance) is cancelled as in learning
            u[:] = self._u_time.at(tr)[0]
        else:
            branch = self.paths.u_exhale if s_slow_dot <= 0.0 else self.paths.u_inhale
            u[:] = branch.at(min(max(s_slow, 0.0), 1.0))[0]
        if self._track_start_s is None:
            self._track_start_s = t
        since = t - self._track_start_s
        if since < self.config.track_blend_s:
            z = np.zeros(6)
            q[:6], v[:6], a[:6] = _blend(
                self.q_hold, z, z, q[:6], v[:6], a[:6], since, self.config.track_blend_s
            )
        # depth: sigma (standoff + D(s)), the focus side from the cardiac-free state
        sig, sig_d, sig_dd = self._sigma()
        pd, pd_d, _ = self.paths.at(s_slow)
        gain = self.paths.cardiac_depth_gain(s_slow)  # depth per metre of cardiac ripple
        reach = self.standoff_m + float(pd[6]) + cardiac * gain
        reach_dot = float(pd_d[6]) * s_slow_dot + (rate - slow_rate) * gain
        q[6] = sig * reach
        v[6] = sig_d * reach + sig * reach_dot
        a[6] = sig_dd * reach + 2.0 * sig_d * reach_dot
        return q, v, a, u

    def status(self) -> dict[str, Any]:
        """JSON-ready sub-state figures."""
        return {
            "sync_state": self.state,
            "breathing_fraction": None if self._s_now is None else float(self._s_now),
            "period_estimate_s": float(self.period_estimate_s()) if self.breaths else None,
            "breaths_seen": len(self.breaths),
            "rejected_breaths": self.rejected_breaths,
            "pauses": self.pauses,
        }
