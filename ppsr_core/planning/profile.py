"""The needle-insertion profile: when and how fast the carriage advances (``docs/timing.md``).

The carriage position on the planning clock is

    p_d(t) = sigma(tau) * (standoff_m + D(t)),   tau = (t - T') / (t_end - T'),

with ``D(t) = |focus(t) - M2(t)|`` the skin-to-focus distance and ``sigma`` a C2 (in fact C3)
ramp from 0 to 1 whose middle is linear in time, so the insertion speed is even over the whole
insertion. Its two ends are blended: over ``blend_s`` the ramp's speed rises from 0 to its
cruise value along the "smootherstep" 10x^3 - 15x^4 + 6x^5, so speed, acceleration and jerk are
continuous. Before ``T'`` the carriage sits at 0 (needle tip at the guide exit); after ``t_end``
``sigma = 1`` and the tip stays on the moving focus.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ppsr_core.errors import InvalidInputError


def _phi(x: np.ndarray) -> np.ndarray:
    """Integral of smootherstep: Phi(x) = 2.5x^4 - 3x^5 + x^6, Phi(1) = 1/2."""
    return x**4 * (2.5 + x * (-3.0 + x))


def _phi_d(x: np.ndarray) -> np.ndarray:
    """Smootherstep 10x^3 - 15x^4 + 6x^5 (0 -> 1, flat at both ends)."""
    return x**3 * (10.0 + x * (-15.0 + 6.0 * x))


def _phi_dd(x: np.ndarray) -> np.ndarray:
    """Derivative of smootherstep: 30x^2 (1 - x)^2."""
    return 30.0 * x**2 * (1.0 - x) ** 2


@dataclass(frozen=True)
class InsertionRamp:
    """Normalised insertion ramp ``sigma(t)`` in [0, 1] on the planning clock.

    Attributes:
        start_s: T', the instant the needle starts moving [s].
        end_s: The instant the ramp reaches 1 (the tip at the focus) [s].
        blend_s: Duration of each of the two smooth blends [s]; at most half the ramp.
    """

    start_s: float
    end_s: float
    blend_s: float = 0.25

    def __post_init__(self) -> None:
        for name in ("start_s", "end_s", "blend_s"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not np.isfinite(v):
                raise InvalidInputError(f"{name} must be a finite number, got {v!r}", **{name: v})
        if self.start_s < 0.0:
            raise InvalidInputError("insertion start must be >= 0 s", start_s=self.start_s)
        if self.end_s <= self.start_s:
            raise InvalidInputError(
                "insertion must end after it starts",
                start_s=self.start_s,
                end_s=self.end_s,
            )
        if self.blend_s < 0.0 or 2.0 * self.blend_s > self.end_s - self.start_s:
            raise InvalidInputError(
                "blend_s must be >= 0 and at most half the insertion time",
                blend_s=self.blend_s,
                insertion_s=self.end_s - self.start_s,
            )

    @property
    def duration_s(self) -> float:
        """Length of the ramp [s]."""
        return self.end_s - self.start_s

    @property
    def cruise_rate_per_s(self) -> float:
        """d sigma / dt in the linear middle [1/s]: 1 / (duration - blend)."""
        return 1.0 / (self.duration_s - self.blend_s)

    def evaluate(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """sigma and its first two time derivatives at ``t_s``.

        Args:
            t_s: Planning-clock instants, shape (N,) [s].

        Returns:
            ``(sigma, sigma_dot [1/s], sigma_ddot [1/s^2])``, each shape (N,).
        """
        t = np.asarray(t_s, dtype=float)
        length = self.duration_s
        b = self.blend_s
        v = self.cruise_rate_per_s
        u = np.clip(t - self.start_s, 0.0, length)  # time since start, clamped to the ramp
        s = np.empty_like(u)
        sd = np.empty_like(u)
        sdd = np.empty_like(u)
        if b > 0.0:
            head = u < b
            tail = u > length - b
        else:
            head = np.zeros(u.shape, dtype=bool)
            tail = head
        mid = ~(head | tail)
        s[mid] = v * (u[mid] - 0.5 * b)
        sd[mid] = v
        sdd[mid] = 0.0
        if b > 0.0:
            x = u[head] / b
            s[head] = v * b * _phi(x)
            sd[head] = v * _phi_d(x)
            sdd[head] = v / b * _phi_dd(x)
            x = (length - u[tail]) / b
            s[tail] = 1.0 - v * b * _phi(x)
            sd[tail] = v * _phi_d(x)
            sdd[tail] = -v / b * _phi_dd(x)
        outside = (t <= self.start_s) | (t >= self.end_s)
        sd[outside] = 0.0
        sdd[outside] = 0.0
        s[t <= self.start_s] = 0.0
        s[t >= self.end_s] = 1.0
        return s, sd, sdd


def carriage_profile(
    ramp: InsertionRamp,
    t_s: np.ndarray,
    standoff_m: float,
    depth_m: np.ndarray,
    depth_dot_m_s: np.ndarray,
    depth_ddot_m_s2: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Carriage position p_d = sigma * (standoff + D) and its exact derivatives.

    Args:
        ramp: The insertion ramp.
        t_s: Planning-clock instants, shape (N,) [s].
        standoff_m: Guide-exit to skin distance along the needle [m].
        depth_m: D(t) = |focus - M2|, shape (N,) [m].
        depth_dot_m_s: dD/dt, shape (N,) [m/s].
        depth_ddot_m_s2: d2D/dt2, shape (N,) [m/s^2].

    Returns:
        ``(p, p_dot, p_ddot)``, each shape (N,) [m], [m/s], [m/s^2].
    """
    s, sd, sdd = ramp.evaluate(t_s)
    reach = standoff_m + np.asarray(depth_m, dtype=float)
    dd = np.asarray(depth_dot_m_s, dtype=float)
    ddd = np.asarray(depth_ddot_m_s2, dtype=float)
    p = s * reach
    pd = sd * reach + s * dd
    pdd = sdd * reach + 2.0 * sd * dd + s * ddd
    return p, pd, pdd


def distance_derivatives(
    rel: np.ndarray, rel_dot: np.ndarray, rel_ddot: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """|r(t)| and its first two time derivatives from r, r', r'' (r = focus - M2).

    Args:
        rel: r(t), shape (N, 3) [m]; must not vanish.
        rel_dot: r'(t), shape (N, 3) [m/s].
        rel_ddot: r''(t), shape (N, 3) [m/s^2].

    Returns:
        ``(D, D_dot, D_ddot)``, each shape (N,).
    """
    d = np.linalg.norm(rel, axis=1)
    d_dot = np.einsum("ij,ij->i", rel, rel_dot) / d
    d_ddot = (
        np.einsum("ij,ij->i", rel_dot, rel_dot) + np.einsum("ij,ij->i", rel, rel_ddot) - d_dot**2
    ) / d
    return d, d_dot, d_ddot
