"""Signal-quality figures of the laser signal, for safety interlocks.

:class:`SignalQualityMonitor` (streaming, one sample at a time) and :class:`SignalQuality`
(one figure per sample of a whole trace, from :meth:`SensorTrace.quality`) report, over a
trailing window: the fraction of valid samples, a noise estimate from second differences of
consecutive valid samples (``std(x[k] - 2 x[k-1] + x[k-2]) / sqrt(6)``, blind to the slow
breathing signal), and the length of the dropout in progress. ``is_ok`` / ``require_ok``
compare them with limits; ``require_ok`` raises :class:`~ppsr_core.errors.SensorFaultError`.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from ppsr_core import validation
from ppsr_core.errors import InvalidInputError, SensorFaultError


@dataclass(frozen=True)
class QualityStatus:
    """Signal quality at one instant (trailing window).

    Attributes:
        t_s: Time of the latest sample [s].
        valid_fraction: Fraction of valid samples in the window, in [0, 1].
        noise_std_m: Noise estimate [m] from second differences of consecutive valid
            samples (0 until one is available).
        dropout_s: Length of the dropout in progress [s] (0 when the latest sample is valid).
    """

    t_s: float
    valid_fraction: float
    noise_std_m: float
    dropout_s: float

    def is_ok(
        self,
        min_valid_fraction: float = 0.8,
        max_noise_std_mm: float = 0.5,
        max_dropout_s: float = 0.5,
    ) -> bool:
        """True when every figure is within its limit."""
        return (
            self.valid_fraction >= min_valid_fraction
            and self.noise_std_m <= max_noise_std_mm * 1e-3
            and self.dropout_s <= max_dropout_s
        )


class SignalQualityMonitor:
    """Streaming signal-quality figures over a trailing window (what an interlock checks).

    Feed every sensor sample to :meth:`update`; O(1) amortised per sample.

    Args:
        window_s: Trailing window length [s], > 0.
    """

    def __init__(self, window_s: float = 1.0) -> None:
        self.window_s = validation.real("window_s", window_s, gt=0.0, le=3600.0)
        self.reset()

    def reset(self) -> None:
        """Forget every sample."""
        self._window: deque[tuple[float, bool, float | None]] = deque()
        self._n_valid = 0
        self._n_d2 = 0
        self._sum_d2 = 0.0
        self._prev: list[float] = []  # the last (up to 2) consecutive valid values
        self._last_t: float | None = None
        self._last_valid_t: float | None = None
        self._first_t: float | None = None
        self._noise = 0.0
        self._status: QualityStatus | None = None

    def update(self, t: float, value: float, valid: bool) -> QualityStatus:
        """Add one sample and return the quality status after it.

        Raises:
            InvalidInputError: t not after the previous sample, or a non-finite valid value.
        """
        t = validation.real("t", t)
        if self._last_t is not None and not t > self._last_t:
            raise InvalidInputError("sample times must increase", t=t, previous_t=self._last_t)
        valid = bool(valid)
        d2: float | None = None
        if valid:
            value = validation.real("value", value)
            if len(self._prev) == 2:
                d2 = (value - 2.0 * self._prev[1] + self._prev[0]) ** 2
            self._prev = [*self._prev[-1:], value]
            self._last_valid_t = t
        else:
            self._prev = []
        if self._first_t is None:
            self._first_t = t
        self._last_t = t
        self._window.append((t, valid, d2))
        self._n_valid += valid
        if d2 is not None:
            self._n_d2 += 1
            self._sum_d2 += d2
        while self._window and self._window[0][0] <= t - self.window_s:
            _, old_valid, old_d2 = self._window.popleft()
            self._n_valid -= old_valid
            if old_d2 is not None:
                self._n_d2 -= 1
                self._sum_d2 -= old_d2
        if self._n_d2 >= 3:
            self._noise = math.sqrt(max(self._sum_d2, 0.0) / (6.0 * self._n_d2))
        since = self._last_valid_t if self._last_valid_t is not None else self._first_t
        self._status = QualityStatus(
            t_s=t,
            valid_fraction=self._n_valid / len(self._window),
            noise_std_m=self._noise,
            dropout_s=0.0 if valid else t - since,
        )
        return self._status

    @property
    def status(self) -> QualityStatus | None:
        """The status after the latest sample (None before any)."""
        return self._status


@dataclass(frozen=True, eq=False)
class SignalQuality:
    """Quality figures of a whole trace, one per sample (trailing window).

    Attributes:
        t_s: Sample times. Shape: (N,) [s].
        valid_fraction: Fraction valid in the window. Shape: (N,).
        noise_std_m: Noise estimate. Shape: (N,) [m].
        dropout_s: Length of the dropout in progress. Shape: (N,) [s].
        window_s: Window length [s].
    """

    t_s: np.ndarray
    valid_fraction: np.ndarray
    noise_std_m: np.ndarray
    dropout_s: np.ndarray
    window_s: float

    def is_ok(
        self,
        min_valid_fraction: float = 0.8,
        max_noise_std_mm: float = 0.5,
        max_dropout_s: float = 0.5,
    ) -> np.ndarray:
        """Per-sample check of every figure against its limit. Shape: (N,) bool."""
        return (
            (self.valid_fraction >= min_valid_fraction)
            & (self.noise_std_m <= max_noise_std_mm * 1e-3)
            & (self.dropout_s <= max_dropout_s)
        )

    def require_ok(
        self,
        min_valid_fraction: float = 0.8,
        max_noise_std_mm: float = 0.5,
        max_dropout_s: float = 0.5,
    ) -> None:
        """Raise at the first sample that fails :meth:`is_ok`.

        Raises:
            SensorFaultError: with ``t_s`` and the figures at the first failing sample.
        """
        ok = self.is_ok(min_valid_fraction, max_noise_std_mm, max_dropout_s)
        if not np.all(ok):
            i = int(np.argmin(ok))
            raise SensorFaultError(
                f"laser signal quality check failed at t = {self.t_s[i]:.3f} s",
                t_s=float(self.t_s[i]),
                valid_fraction=float(self.valid_fraction[i]),
                noise_std_mm=float(self.noise_std_m[i] * 1e3),
                dropout_s=float(self.dropout_s[i]),
            )
