"""Irregular breathing: Lujan cycles of random period and depth, plus a slow baseline drift.

Cycle k starts (end of expiration) at ``t_k``, lasts ``T_k`` and has depth ``A_k``:

    s(t) = A_k sin^{2n}(pi (t - t_k) / T_k)      for t_k <= t < t_k + T_k,

with ``t_0 = 0``, ``t_{k+1} = t_k + T_k``. ``T_k / T`` and ``A_k`` are independent log-normal
draws of mean 1 and the given coefficients of variation, clipped to PERIOD_CLIP and
AMPLITUDE_CLIP (so a deep breath has s > 1). Cycles join at ends of expiration, where s and
ds/dt are 0 on both sides (d2s/dt2 too for n >= 2): the trace is continuous and
differentiable. The hysteresis waveform is ``A_k sin^3(2u)`` (0 with zero slope at the
joins). Outside ``[0, end_s)`` breathing continues with nominal cycles (period T, depth 1).

The baseline drifts linearly at ``drift_mm_per_min`` (e.g. a patient slowly settling); it is
kept apart from s and added by :class:`~ppsr_core.physiology.motion.Physiology` along its
``drift_direction``.

Determinism: periods and depths come from two separate streams seeded by ``seed``; the same
seed gives the same trace, and a longer ``duration_s`` extends it without changing the
cycles already drawn.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ppsr_core.physiology import _checks
from ppsr_core.physiology.breathing import (
    EXPONENT_RANGE,
    PERIOD_RANGE_S,
    ArrayOrFloat,
    BreathingWaveforms,
    loop,
    lujan,
)

#: Cycle period clipped to this range, as a fraction of the nominal period.
PERIOD_CLIP: tuple[float, float] = (0.4, 2.5)
#: Cycle depth (s at end of inhalation) clipped to this range.
AMPLITUDE_CLIP: tuple[float, float] = (0.2, 3.0)
#: Largest accepted coefficient of variation (period and depth).
MAX_CV: float = 1.0
#: Longest trace [s] (24 h).
MAX_DURATION_S: float = 86400.0


def _lognormal_unit_mean(rng: np.random.Generator, cv: float, size: int) -> np.ndarray:
    """Log-normal draws with mean 1 and coefficient of variation ``cv`` (exactly 1 if cv 0)."""
    sigma = math.sqrt(math.log1p(cv * cv))
    return rng.lognormal(mean=-0.5 * sigma * sigma, sigma=sigma, size=size)


@dataclass(frozen=True, eq=False)
class IrregularBreathing(BreathingWaveforms):
    """Seeded breathing with cycle-to-cycle variation of period and depth, and drift.

    Args:
        seed: Non-negative integer seed.
        period_s: Nominal (mean) period T [s].
        period_cv: Coefficient of variation of the cycle period, in [0, 1].
        amplitude_cv: Coefficient of variation of the cycle depth, in [0, 1].
        drift_mm_per_min: Baseline drift rate [mm/min] (signed), |rate| <= 60.
        exponent_n: Lujan exponent n of every cycle.
        duration_s: Time span the random cycles cover, from 0 [s] (<= 24 h).

    Attributes:
        cycle_starts_s: Ends of expiration t_k (ground truth). Shape: (K,) [s], read-only.
        cycle_periods_s: T_k. Shape: (K,) [s], read-only.
        cycle_amplitudes: A_k. Shape: (K,), read-only.
        inhalation_peaks_s: Ends of inhalation t_k + T_k / 2 (ground truth). Shape: (K,) [s].

    ``cycle_starts(t0, t1)`` and ``inhalation_peaks(t0, t1)`` continue with nominal cycles
    outside the random span; ``fraction`` may exceed 1 on deep breaths, and its second
    derivative is continuous at the joins for n >= 2.

    Raises:
        InvalidInputError: a negative seed or CV, a non-finite or out-of-range parameter.
    """

    seed: int
    period_s: float = 4.0
    period_cv: float = 0.15
    amplitude_cv: float = 0.20
    drift_mm_per_min: float = 0.5
    exponent_n: int = 2
    duration_s: float = 600.0
    cycle_starts_s: np.ndarray = field(init=False, repr=False)
    cycle_periods_s: np.ndarray = field(init=False, repr=False)
    cycle_amplitudes: np.ndarray = field(init=False, repr=False)
    inhalation_peaks_s: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "seed", _checks.integer("seed", self.seed, ge=0, le=2**63 - 1))
        lo, hi = PERIOD_RANGE_S
        set_(self, "period_s", _checks.real("period_s", self.period_s, ge=lo, le=hi))
        set_(self, "period_cv", _checks.real("period_cv", self.period_cv, ge=0.0, le=MAX_CV))
        set_(
            self, "amplitude_cv", _checks.real("amplitude_cv", self.amplitude_cv, ge=0.0, le=MAX_CV)
        )
        set_(
            self,
            "drift_mm_per_min",
            _checks.real("drift_mm_per_min", self.drift_mm_per_min, ge=-60.0, le=60.0),
        )
        n_lo, n_hi = EXPONENT_RANGE
        set_(self, "exponent_n", _checks.integer("exponent_n", self.exponent_n, ge=n_lo, le=n_hi))
        set_(
            self,
            "duration_s",
            _checks.real("duration_s", self.duration_s, gt=0.0, le=MAX_DURATION_S),
        )
        n_max = math.ceil(self.duration_s / (PERIOD_CLIP[0] * self.period_s)) + 1
        rng_period = np.random.default_rng([self.seed, 0])
        rng_depth = np.random.default_rng([self.seed, 1])
        periods = self.period_s * np.clip(
            _lognormal_unit_mean(rng_period, self.period_cv, n_max), *PERIOD_CLIP
        )
        depths = np.clip(_lognormal_unit_mean(rng_depth, self.amplitude_cv, n_max), *AMPLITUDE_CLIP)
        ends = np.cumsum(periods)
        count = int(np.searchsorted(ends, self.duration_s, side="left")) + 1  # covers duration
        starts = np.concatenate(([0.0], ends[: count - 1]))
        periods, depths = periods[:count], depths[:count]
        set_(self, "cycle_starts_s", _checks.readonly(starts))
        set_(self, "cycle_periods_s", _checks.readonly(periods.copy()))
        set_(self, "cycle_amplitudes", _checks.readonly(depths.copy()))
        set_(self, "inhalation_peaks_s", _checks.readonly(starts + 0.5 * periods))

    # -- derived ------------------------------------------------------------------------------

    @property
    def end_s(self) -> float:
        """End of the last random cycle (>= duration_s) [s]."""
        return float(self.cycle_starts_s[-1] + self.cycle_periods_s[-1])

    @property
    def drift_m_per_s(self) -> float:
        """Baseline drift rate [m/s]."""
        return self.drift_mm_per_min * 1e-3 / 60.0

    def _locate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Time into the cycle, cycle period and depth for each t (nominal outside)."""
        starts = self.cycle_starts_s
        k = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, starts.size - 1)
        inside = (t >= 0.0) & (t < self.end_s)
        outside_tau = np.mod(np.where(t < 0.0, t, t - self.end_s), self.period_s)
        tau = np.where(inside, t - starts[k], outside_tau)
        period = np.where(inside, self.cycle_periods_s[k], self.period_s)
        depth = np.where(inside, self.cycle_amplitudes[k], 1.0)
        return tau, period, depth

    def _eval(self, t: ArrayOrFloat, order: int, waveform: str) -> ArrayOrFloat:
        arr, scalar = _checks.times(t)
        tau, period, depth = self._locate(arr)
        omega = math.pi / period
        u = omega * tau
        parts = lujan(u, self.exponent_n) if waveform == "fraction" else loop(u)
        return _checks.out(depth * parts[order] * omega**order, scalar)

    # -- the Breathing interface ------------------------------------------------------------------

    def baseline(self, t: ArrayOrFloat) -> ArrayOrFloat:
        """Baseline drift ``drift_m_per_s * t`` [m]."""
        arr, scalar = _checks.times(t)
        return _checks.out(self.drift_m_per_s * arr, scalar)

    def baseline_dot(self, t: ArrayOrFloat) -> ArrayOrFloat:
        """Drift speed [m/s] (constant)."""
        arr, scalar = _checks.times(t)
        return _checks.out(np.full_like(arr, self.drift_m_per_s), scalar)

    def baseline_ddot(self, t: ArrayOrFloat) -> ArrayOrFloat:
        """Zeros [m/s^2]."""
        arr, scalar = _checks.times(t)
        return _checks.out(np.zeros_like(arr), scalar)

    # -- ground-truth event times -----------------------------------------------------------------

    def _events(self, offset: float, t_start: float, t_end: float) -> np.ndarray:
        t0 = _checks.real("t_start", t_start)
        t1 = _checks.real("t_end", t_end, ge=t0)
        T, end = self.period_s, self.end_s
        before = offset * T + T * np.arange(math.floor(t0 / T) - 1, 0)
        inner = self.cycle_starts_s + offset * self.cycle_periods_s
        n_after = max(0, math.ceil((t1 - end) / T) + 1)
        after = end + offset * T + T * np.arange(n_after)
        events = np.concatenate((before[before < 0.0], inner, after))
        return events[(events >= t0 - 1e-12) & (events <= t1 + 1e-12)]
