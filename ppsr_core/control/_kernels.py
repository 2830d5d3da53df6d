"""Compiled glue of the learning loop (numba), between the two pinocchio calls of a step.

Imported lazily by ``ilc`` (numba compiles on first use and caches next to this file).

Workspace ``W`` (float64, shape (N + 11, 28)), one array so each call passes few arguments:

* rows ``0 .. N-1``: columns 0-6 q_i, 7-13 q'_i (the record), 14-20 the RNEA acceleration
  constant ``c_acc_i``, 21-27 the plant-side constant ``c_plant_i``;
* row ``N``: q, ``N+1``: q', ``N+2``: the RNEA acceleration command, ``N+3``: the plant-side
  offset p, ``N+4``: ``tanh(q' / eps)`` (columns 0-6);
* rows ``N+5 .. N+9``: feedback Kp, Kd, viscous Fv, Coulomb Fc, 1/eps; row ``N+10``: dt.

Per step: ``tau = rnea(q, q', a_cmd)``; ``add_plant_offset(tau, W)`` turns it into the plant
actuation (arm torques + p, carriage force = p[6] = its PD + learned force - friction -
disturbance); ``a = aba(q, q', tau)``; ``integrate(i, a, W)`` does semi-implicit Euler,
records sample i + 1 and prepares its command and offset.
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: Extra rows of the workspace after the N record rows.
EXTRA_ROWS = 11
WIDTH = 28


def _jit(fn):
    """njit with the on-disk cache, or without it where no cache folder is writable."""
    try:
        return njit(cache=True, nogil=True)(fn)
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        return njit(nogil=True)(fn)


@_jit
def add_plant_offset(tau: np.ndarray, W: np.ndarray) -> None:  # noqa: N803
    """tau[0:6] += p[0:6]; tau[6] = p[6] (the carriage has its own channel)."""
    n = W.shape[0] - EXTRA_ROWS
    for j in range(6):
        tau[j] += W[n + 3, j]
    tau[6] = W[n + 3, 6]


@_jit
def integrate(i: int, a: np.ndarray, W: np.ndarray) -> None:  # noqa: N803
    """Semi-implicit Euler from sample i with acceleration a; prepare sample i + 1."""
    n = W.shape[0] - EXTRA_ROWS
    s = n
    par = n + 5
    dt = W[n + 10, 0]
    k = i + 1
    for j in range(7):
        vn = W[s + 1, j] + dt * a[j]
        qn = W[s, j] + dt * vn
        W[s, j] = qn
        W[s + 1, j] = vn
        W[k, j] = qn
        W[k, 7 + j] = vn
        W[s + 4, j] = np.tanh(vn * W[par + 4, j])
    for j in range(7):
        q = W[s, j]
        v = W[s + 1, j]
        friction = W[par + 2, j] * v + W[par + 3, j] * W[s + 4, j]
        if j < 6:
            W[s + 2, j] = W[k, 14 + j] - W[par, j] * q - W[par + 1, j] * v
            W[s + 3, j] = W[k, 21 + j] - friction
        else:
            W[s + 2, j] = W[k, 14 + j]
            W[s + 3, j] = W[k, 21 + j] - W[par, j] * q - W[par + 1, j] * v - friction
