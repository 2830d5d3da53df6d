"""Breathing wave-peak (end of inhalation) detection on the noisy laser signal.

Both detectors time a peak the same way: a least-squares parabola through the smoothed signal
within ``fit_half_window_s`` of the candidate, re-centred on its vertex until it settles, so
the reported time is the estimated peak time, not a sample time nor the confirmation time.
The smoothing kernels are symmetric in time (zero-phase offline; a moving average placed at
its centroid time online), so a symmetric peak keeps its time while noise and the cardiac
ripple are averaged out.

- :func:`detect_peaks` (offline, whole trace): gaps bridged by interpolation, zero-phase
  Butterworth low-pass (``scipy.signal.sosfiltfilt``), ``scipy.signal.find_peaks`` with a
  prominence and a minimum distance, then the parabola refinement (on the raw valid samples
  instead when a bridged gap lies within the filter's reach of the peak).
- :class:`PeakDetector` (online, causal; what the synchronizer uses): sees one sample at a
  time, smooths with a trailing moving average of ``smooth_s``, tracks the running maximum,
  and confirms a peak once the smoothed signal has fallen ``prominence_m`` below it AND
  ``fit_half_window_s`` of smoothed data exist after it.

Confirmation latency of the online detector (confirmation time - true peak time, in the
sensor's time base) is ``max(fit_half_window_s, t_fall) + smooth_s / 2``, ``t_fall`` being the
time the smoothed signal needs to fall by ``prominence_m`` after the peak (for a Lujan peak of
amplitude a, exponent n, period T: ``t_fall ~ (T / pi) sqrt(p / (n a))``, 0.29 s for T = 4 s,
n = 2, a = 6 mm, p = 1 mm). With the defaults (0.7 s, 0.3 s) that is ~0.86 s, well inside the
synchronizer's T/2 = 2 s delay. Measured (tests/core/test_sensor.py, 100 Hz, 0.1 mm noise, 6 mm
skin travel, regular and irregular breathing, with and without a human heartbeat): peak-time
error at most ~7 ms (rms ~2-3 ms), i.e. below one sample period. A shorter window gives a
shorter latency and a larger error (error ~ W^-1.5); setting ``smooth_s`` to the cardiac
period cancels the heartbeat ripple exactly.

A peak whose fit window lacks valid data (a dropout at the peak, too few samples) is rejected
rather than guessed: a missed trigger costs one breathing cycle, a wrong one a misplaced needle.
Times are in the trace's time base; pass ``sensor_latency_s`` to subtract the sensor latency.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.signal import butter, find_peaks, sosfiltfilt

from ppsr_core import validation
from ppsr_core.errors import InvalidInputError

#: Fewest valid samples a parabola fit uses.
MIN_FIT_SAMPLES: int = 7
#: Fewest valid samples on each side of the vertex.
MIN_SIDE_SAMPLES: int = 3
#: Smallest fraction of the expected samples that must be valid on EACH side of the vertex
#: (a one-sided gap would bias the fit of a non-parabolic peak).
MIN_FIT_COVERAGE: float = 0.75


def _fit_peak(
    t: np.ndarray, x: np.ndarray, guess: float, half_window_s: float, dt: float
) -> tuple[float, float] | None:
    """Vertex (time, value) of a parabola through the samples near ``guess``.

    The window is symmetric about the current centre and shrinks to the data available on
    either side; it is re-centred on the vertex up to four times. Returns None when the
    window holds too few samples or is less than half the desired width (the peak cannot be
    timed). When the parabola is not a
    maximum or its vertex leaves the window, the centre found so far is returned.

    Args:
        t: Valid sample times, increasing. Shape: (M,) [s].
        x: Valid sample values. Shape: (M,) [m].
        guess: Initial centre [s].
        half_window_s: Desired half width [s].
        dt: Nominal sample period [s] (for the coverage check).
    """
    if t.size < MIN_FIT_SAMPLES:
        return None
    centre = guess
    value = float(np.interp(centre, t, x))
    for _ in range(4):
        half = min(half_window_s, centre - t[0], t[-1] - centre)
        lo, hi = np.searchsorted(t, [centre - half, centre + half + 1e-12])
        tt, xx = t[lo:hi] - centre, x[lo:hi]
        n_side = min(int(np.sum(tt < 0)), int(np.sum(tt > 0)))
        if (
            half < 0.5 * half_window_s
            or tt.size < MIN_FIT_SAMPLES
            or n_side < max(MIN_SIDE_SAMPLES, MIN_FIT_COVERAGE * half / dt)
        ):
            return None
        scale = half
        a, b, c = np.polyfit(tt / scale, xx, 2)
        if not a < 0:
            return centre, value
        vertex = -b / (2.0 * a)
        if abs(vertex) > 1.0:
            return centre, value
        centre += vertex * scale
        value = float(c - b * b / (4.0 * a))
        if abs(vertex * scale) < 1e-3 * dt:
            break
    return centre, value


def _covered(t_valid: np.ndarray, centre: float, half_window_s: float, dt: float) -> bool:
    """Whether enough valid raw samples surround ``centre`` (so a peak is not invented in a
    gap that the interpolation bridged)."""
    lo, mid, hi = np.searchsorted(t_valid, [centre - half_window_s, centre, centre + half_window_s])
    n_side = min(mid - lo, hi - mid)
    return hi - lo >= MIN_FIT_SAMPLES and n_side >= max(
        MIN_SIDE_SAMPLES, MIN_FIT_COVERAGE * half_window_s / dt
    )


def _has_gap(t_valid: np.ndarray, t_lo: float, t_hi: float, dt: float) -> bool:
    """Whether valid samples are missing somewhere in ``[t_lo, t_hi]``."""
    lo, hi = np.searchsorted(t_valid, [t_lo, t_hi])
    inner = t_valid[max(lo - 1, 0) : hi + 1]
    return inner.size < 2 or bool(np.max(np.diff(inner)) > 1.5 * dt)


def _validate_trace(
    t_s: Any, value_m: Any, valid: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t, _ = validation.times(t_s, "t_s")
    x, _ = validation.times(value_m, "value_m")
    if t.ndim != 1 or x.shape != t.shape:
        raise InvalidInputError(
            "t_s and value_m must be 1-D arrays of equal length",
            shapes=[list(t.shape), list(x.shape)],
        )
    if valid is None:
        ok = np.ones(t.shape, dtype=bool)
    else:
        ok = np.asarray(valid)
        if ok.shape != t.shape or ok.dtype != np.bool_:
            raise InvalidInputError("valid must be a boolean array shaped like t_s")
    if t.size > 1 and not np.all(np.diff(t) > 0):
        raise InvalidInputError("t_s must be strictly increasing")
    return t, x, ok


def detect_peaks(
    t_s: Any,
    value_m: Any,
    valid: Any = None,
    *,
    min_period_s: float = 1.5,
    prominence_m: float | None = None,
    cutoff_hz: float | None = None,
    fit_half_window_s: float = 0.6,
    sensor_latency_s: float = 0.0,
) -> np.ndarray:
    """Peak (end-of-inhalation) times of a noisy breathing signal, offline.

    Args:
        t_s: Sample times, strictly increasing (about uniform). Shape: (N,) [s].
        value_m: Signal, peaks = end of inhalation (e.g. a laser trace). Shape: (N,) [m].
        valid: Sample validity (None = all valid); invalid samples are ignored. Shape: (N,).
        min_period_s: Peaks closer than this are merged (the larger kept) [s], > 0.
        prominence_m: Minimum prominence of a peak [m]; None = adaptive: the larger of 30 % of
            the smoothed signal's 2-98 percentile range and 5x the noise estimate.
        cutoff_hz: Low-pass cutoff for the candidate search [Hz]; None = 1 / min_period_s.
        fit_half_window_s: Half width of the parabola fit around each peak [s]; a peak
            without enough valid samples in it is dropped.
        sensor_latency_s: Subtracted from every time (the sensor's latency) [s].

    Returns:
        Peak times, increasing. Shape: (K,) [s].

    Raises:
        InvalidInputError: mismatched shapes, non-finite values, times not increasing, or a
            bad option.
    """
    t, x, ok = _validate_trace(t_s, value_m, valid)
    min_period_s = validation.real("min_period_s", min_period_s, gt=0.0)
    fit_half_window_s = validation.real("fit_half_window_s", fit_half_window_s, gt=0.0)
    sensor_latency_s = validation.real("sensor_latency_s", sensor_latency_s, ge=0.0)
    if prominence_m is not None:
        prominence_m = validation.real("prominence_m", prominence_m, gt=0.0)
    tv, xv = t[ok], x[ok]
    if tv.size < 2 * MIN_FIT_SAMPLES:
        return np.zeros(0)
    dt = float(np.median(np.diff(t)))
    fs = 1.0 / dt
    cutoff = 1.0 / min_period_s if cutoff_hz is None else cutoff_hz
    cutoff = validation.real("cutoff_hz", cutoff, gt=0.0)
    n_grid = int(round((tv[-1] - tv[0]) / dt)) + 1
    grid = tv[0] + dt * np.arange(n_grid)
    xg = np.interp(grid, tv, xv)  # gaps bridged for filtering only
    sos = butter(2, min(cutoff, 0.45 * fs), fs=fs, output="sos")
    smooth = sosfiltfilt(sos, xg) if n_grid > 30 else xg
    if prominence_m is None:
        d2 = np.diff(xv, 2)
        noise = float(np.median(np.abs(d2))) / 0.6745 / math.sqrt(6.0) if d2.size else 0.0
        spread = float(np.percentile(smooth, 98) - np.percentile(smooth, 2))
        prominence_m = max(0.3 * spread, 5.0 * noise, 1e-9)
    candidates, _ = find_peaks(
        smooth, prominence=prominence_m, distance=max(1, int(round(min_period_s / dt)))
    )
    margin = fit_half_window_s + 1.0 / cutoff  # reach of the fit plus the filter's memory
    times = []
    for i in candidates:
        guess = float(grid[i])
        if _has_gap(tv, guess - margin, guess + margin, dt):
            fit = _fit_peak(tv, xv, guess, fit_half_window_s, dt)  # bridged gap: raw samples
        else:
            fit = _fit_peak(grid, smooth, guess, fit_half_window_s, dt)
        if fit is not None and _covered(tv, fit[0], fit_half_window_s, dt):
            times.append(fit[0] - sensor_latency_s)
    return np.array(sorted(times), dtype=np.float64)


@dataclass(frozen=True)
class PeakEvent:
    """A confirmed wave peak.

    Attributes:
        peak_time_s: Estimated peak time, sensor latency subtracted [s].
        confirmed_at_s: Time of the sample that confirmed it [s].
        value_m: Fitted peak value [m].
        latency_s: confirmed_at_s - peak_time_s [s].
    """

    peak_time_s: float
    confirmed_at_s: float
    value_m: float

    @property
    def latency_s(self) -> float:
        """Confirmation latency [s]."""
        return self.confirmed_at_s - self.peak_time_s


class PeakDetector:
    """Online (causal) wave-peak detector, one sample at a time.

    State machine: ``seeking_trough`` (track the minimum of the smoothed signal; armed once
    it rises ``prominence_m`` above it) -> ``seeking_peak`` (track the maximum; confirm once
    it falls ``prominence_m`` below and ``fit_half_window_s`` of data follow the maximum) ->
    report the refined peak time -> ``seeking_trough``. The first peak therefore needs a rise
    of ``prominence_m`` before it. A gap in valid data longer than ``max_gap_s`` resets the
    state machine; a peak within ``min_period_s`` of the previous one, or whose fit window lacks
    data, is rejected (counted in :attr:`rejected`).

    Args:
        prominence_m: Rise and fall needed around a peak [m], > 0 (pick ~10-30 % of the
            expected breathing amplitude, well above noise and cardiac ripple).
        min_period_s: Shortest accepted time between peaks [s].
        smooth_s: Length of the trailing moving average [s] (the cardiac period cancels the
            heartbeat ripple); adds smooth_s / 2 to the latency.
        fit_half_window_s: Half width of the parabola fit [s]; also the least time waited
            after the peak (error ~ fit_half_window_s^-1.5, latency ~ fit_half_window_s).
        max_gap_s: A gap in valid samples longer than this resets the detector [s].
        sensor_latency_s: Subtracted from reported peak times [s].

    Raises:
        InvalidInputError: a non-finite or out-of-range option.
    """

    def __init__(
        self,
        *,
        prominence_m: float = 1e-3,
        min_period_s: float = 1.5,
        smooth_s: float = 0.3,
        fit_half_window_s: float = 0.7,
        max_gap_s: float = 0.5,
        sensor_latency_s: float = 0.0,
    ) -> None:
        self.prominence_m = validation.real("prominence_m", prominence_m, gt=0.0)
        self.min_period_s = validation.real("min_period_s", min_period_s, ge=0.0)
        self.smooth_s = validation.real("smooth_s", smooth_s, ge=0.0, le=10.0)
        self.fit_half_window_s = validation.real(
            "fit_half_window_s", fit_half_window_s, gt=0.0, le=10.0
        )
        self.max_gap_s = validation.real("max_gap_s", max_gap_s, gt=0.0)
        self.sensor_latency_s = validation.real("sensor_latency_s", sensor_latency_s, ge=0.0)
        self._buffer_s = max(10.0, 4.0 * self.fit_half_window_s + self.smooth_s)
        self.reset()

    def reset(self) -> None:
        """Forget all samples and peaks."""
        self._smooth: deque[tuple[float, float]] = deque()  # (centroid t, MA) for fits
        self._ma: deque[tuple[float, float]] = deque()  # valid (t, x) in the moving average
        self._ma_sum_t = 0.0
        self._ma_sum_x = 0.0
        self._last_t: float | None = None
        self._last_valid_t: float | None = None
        self._dt: float | None = None
        self.events: list[PeakEvent] = []
        self.rejected = 0
        self._rearm()

    def _rearm(self) -> None:
        self.state = "seeking_trough"
        self._extreme = math.inf  # running min (seeking_trough) or max (seeking_peak)
        self._extreme_t = 0.0

    @property
    def last_event(self) -> PeakEvent | None:
        """The latest confirmed peak, or None."""
        return self.events[-1] if self.events else None

    def update(self, t: float, value: float, valid: bool = True) -> float | None:
        """Feed one sample; return the estimated peak time when a peak is confirmed.

        Args:
            t: Sample time [s], increasing.
            value: Reading [m] (ignored when not valid; must be finite when valid).
            valid: False during a dropout.

        Returns:
            The peak time [s] (sensor latency subtracted), or None.

        Raises:
            InvalidInputError: t not increasing, or a non-finite valid value.
        """
        t = validation.real("t", t)
        if self._last_t is not None and not t > self._last_t:
            raise InvalidInputError("sample times must increase", t=t, previous_t=self._last_t)
        if self._last_t is not None:
            step = t - self._last_t
            self._dt = step if self._dt is None else min(self._dt, step)
        self._last_t = t
        if not bool(valid):
            return None
        x = validation.real("value", value)
        if self._last_valid_t is not None and t - self._last_valid_t > self.max_gap_s:
            self._ma.clear()
            self._ma_sum_t = self._ma_sum_x = 0.0
            self._rearm()
        self._last_valid_t = t
        self._ma.append((t, x))
        self._ma_sum_t += t
        self._ma_sum_x += x
        while self._ma[0][0] <= t - self.smooth_s and len(self._ma) > 1:
            old_t, old_x = self._ma.popleft()
            self._ma_sum_t -= old_t
            self._ma_sum_x -= old_x
        n = len(self._ma)
        y, y_t = self._ma_sum_x / n, self._ma_sum_t / n  # smoothed value at its centroid time
        self._smooth.append((y_t, y))
        while self._smooth[0][0] < y_t - self._buffer_s:
            self._smooth.popleft()
        return self._step(t, y, y_t)

    def _step(self, t: float, y: float, y_t: float) -> float | None:
        p = self.prominence_m
        if self.state == "seeking_trough":
            if y < self._extreme:
                self._extreme, self._extreme_t = y, y_t
            elif y > self._extreme + p:
                self.state = "seeking_peak"
                self._extreme, self._extreme_t = y, y_t
            return None
        if y > self._extreme:
            self._extreme, self._extreme_t = y, y_t
            return None
        if y >= self._extreme - p or y_t - self._extreme_t < self.fit_half_window_s:
            return None
        guess = self._extreme_t
        self._rearm()
        self._extreme, self._extreme_t = y, y_t
        last = self.events[-1].peak_time_s + self.sensor_latency_s if self.events else None
        if last is not None and guess - last < self.min_period_s:
            self.rejected += 1
            return None
        data = np.array(self._smooth)
        fit = _fit_peak(data[:, 0], data[:, 1], guess, self.fit_half_window_s, self._dt or 1.0)
        if fit is None:
            self.rejected += 1
            return None
        event = PeakEvent(fit[0] - self.sensor_latency_s, t, fit[1])
        self.events.append(event)
        return event.peak_time_s

    def process(self, t_s: Any, value_m: Any, valid: Any = None) -> np.ndarray:
        """Feed a whole trace sample by sample; return the peak times confirmed. Shape: (K,)."""
        t, x, ok = _validate_trace(t_s, value_m, valid)
        found = [
            self.update(ti, xi, vi)
            for ti, xi, vi in zip(t.tolist(), x.tolist(), ok.tolist(), strict=True)
        ]
        return np.array([f for f in found if f is not None], dtype=np.float64)
