"""Controller and learning gains of both channels, and how the paper's gains map onto them.

The formulation (``ppsr_core.control.controllers``):

* Arm channel, computed torque through RNEA on the controller's (perturbed) model::

      tau_arm = rnea_ctrl(q, q', q''_d + arm_kp * e + arm_kd * e' + u_arm)

  so ``arm_kp`` [1/s^2] and ``arm_kd`` [1/s] are acceleration-level gains (the closed loop is
  ``e'' + arm_kd e' + arm_kp e = -(u* - u)`` per joint) and the learned ``u_arm`` is an
  acceleration [rad/s^2].
* Actuator channel, PD on the linear-motor carriage (C = G = 0 in this controller)::

      F = actuator_kp * e + actuator_kd * e' + u_act

  ``actuator_kp`` [N/m], ``actuator_kd`` [N s/m], learned force ``u_act`` [N].
* PD-type ILC on both channels, after each iteration k + 1::

      u_{k+1}(t) = (1 - forgetting) u_k(t) + ilc_kp e_{k+1}(t + lead) + ilc_kd e'_{k+1}(t + lead)

  then the optional zero-phase Q-filter (``scipy.signal.filtfilt``, Butterworth of order
  ``q_filter_order`` at ``q_filter_hz``; 0 = off). ``e'`` is the backward difference of ``e``
  (for the semi-implicit Euler plant that is the measured velocity against the discretely
  consistent desired one; against the analytic q'_d the learning would settle where
  ``Kp e = -Kd (dt / 2) q''_d``). ``ilc_lead_steps`` reads the error that many samples ahead
  of the input: one sample because an input applied in step i first shows in the state of
  sample i + 1 (Bristow et al. 2006, eq. 3), the rest a phase lead (Longman 2000) that keeps
  ``|1 - L P|`` below 1 to higher frequencies; with the Q-filter at 80 Hz this took the paper
  scenario from 3.7e-3 mm (lead 1, Q 40 Hz) to 5.8e-4 mm after 20 iterations.

Mapping of the paper's section 8 values (its names are inconsistent) and what is used here:

==================  ======================  ===========================  ===================
paper name          paper value             here                         default
==================  ======================  ===========================  ===================
PID_Kp              20                      ``arm_kp`` (all joints)      400 (see 1)
PID_Kd              5                       ``arm_kd`` (all joints)      40 (see 1)
Kp_robot            3000                    ``actuator_kp``              3000 (kept)
Kd_robot            1500                    ``actuator_kd``              55 (see 2)
Kp (6-vector)       0.05 10 100 5 4000 100  ``arm_ilc_kp``               400 each (see 3)
Kd (6-vector)       1.5 10 100 2 40 20      ``arm_ilc_kd``               40 each (see 3)
Gain (6-vector)     0 0 0 0 0 0             ``arm_ilc_forgetting``       0 each (kept)
Kp_motor            0.1                     ``actuator_ilc_kp``          3000 (see 4)
Kd_motor            -10                     ``actuator_ilc_kd``          55 (see 4)
==================  ======================  ===========================  ===================

1. PID_Kp = 20, PID_Kd = 5 map one to one onto the computed-torque gains, but that loop
   (omega_n = 4.5 rad/s, zeta = 0.56) is too soft for PD-type learning in this formulation:
   with ``L = Kp + Kd s`` the learning factor ``|1 - L P(jw)|`` exceeds 1 above ~1 Hz (the
   plan's insertion blends and friction reversals have content there), so the error
   stalls or grows unless a Q-filter throws the band away, and the first iteration misses by
   centimetres (paper scenario, measured: 51 mm in iteration 1, still 3.5 mm in iteration
   20; 0.45 mm with a 5 Hz Q-filter and a 50-sample lead). 400 / 40 (omega_n = 20 rad/s,
   zeta = 1) satisfy ``Kd^2 > 2 Kp``, for which ``|1 - L P| = w^2 / |Kp - w^2 + j w Kd| < 1``
   at every frequency.
2. Kd_robot = 1500 N s/m on the 0.25 kg carriage gives ``dt Kd / m = 6`` at 1 kHz: a sampled
   PD with that derivative gain is unstable (the limit is 2). Kp_robot = 3000 is kept and the
   derivative gain set for critical damping, ``2 sqrt(Kp m) = 55`` N s/m.
3. The paper's arm ILC vectors span five decades (0.05 ... 4000) and have no unit; read as
   acceleration-level gains against arm_kp they diverge at DC on joints 3, 5 and 6
   (``|1 - Kp_ilc / Kp| > 1``) and learn nothing on joint 1 (measured: with PID 20 / 5 they
   leave the joint limits in iteration 2; ``tests/core/test_control_ilc.py`` keeps that check).
   The learning filter is set equal to the feedback (``L = C``), the classical choice with
   the bound of note 1.
4. Kp_motor = 0.1 N/m against a 3000 N/m loop learns ~3e-5 of the error per iteration, and a
   negative derivative learning gain makes ``Re(L P) < 0`` at high frequency (divergent).
   As for the arm, ``L = C``: 3000 N/m and 55 N s/m.

Which gains apply when (``Gains.LIVE`` / ``Gains.NEXT_UPDATE``): the feedback gains
(``arm_kp``, ``arm_kd``, ``actuator_kp``, ``actuator_kd``) apply live: the learner reads the
gains provider before every iteration (the feedback gains then hold for that whole iteration,
since the fused loop bakes them into one matrix) and the puncture run reads them at every
control step. The learning gains (``*_ilc_*``, ``q_filter_*``, ``ilc_lead_steps``) apply at the
next ILC update, i.e. to the input of the next iteration.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from ppsr_core.errors import InvalidInputError

N_ARM = 6

#: name -> (lower, upper, length, unit); length 0 = scalar.
_LIMITS: dict[str, tuple[float, float, int, str]] = {
    "arm_kp": (0.0, 1.0e4, N_ARM, "1/s^2"),
    "arm_kd": (0.0, 400.0, N_ARM, "1/s"),
    "actuator_kp": (0.0, 1.0e5, 0, "N/m"),
    "actuator_kd": (0.0, 200.0, 0, "N s/m"),
    "arm_ilc_kp": (0.0, 1.0e5, N_ARM, "1/s^2"),
    "arm_ilc_kd": (0.0, 1.0e4, N_ARM, "1/s"),
    "arm_ilc_forgetting": (0.0, 0.5, N_ARM, "1"),
    "actuator_ilc_kp": (0.0, 1.0e6, 0, "N/m"),
    "actuator_ilc_kd": (0.0, 1.0e4, 0, "N s/m"),
    "actuator_ilc_forgetting": (0.0, 0.5, 0, "1"),
    "q_filter_hz": (0.0, 500.0, 0, "Hz"),
    "q_filter_order": (1.0, 8.0, 0, "1"),
    "ilc_lead_steps": (0.0, 50.0, 0, "samples"),
}
_INTEGER_FIELDS = frozenset({"q_filter_order", "ilc_lead_steps"})


def _vec(value: float) -> tuple[float, ...]:
    return (float(value),) * N_ARM


@dataclass(frozen=True)
class Gains:
    """Feedback and learning gains of the arm (6 joints) and the actuator (1 axis).

    Construct with keyword arguments (validated) or take the defaults; ``replace`` returns a
    validated copy. Per-joint fields accept a scalar (broadcast) or 6 values and are stored as
    tuples. See the module docstring for units, the paper mapping and live/next-update rules.

    Attributes:
        arm_kp: Computed-torque proportional gains, 6 values [1/s^2].
        arm_kd: Computed-torque derivative gains, 6 values [1/s].
        actuator_kp: Carriage PD proportional gain [N/m].
        actuator_kd: Carriage PD derivative gain [N s/m].
        arm_ilc_kp: Arm learning gains on the position error, 6 values [1/s^2].
        arm_ilc_kd: Arm learning gains on the velocity error, 6 values [1/s].
        arm_ilc_forgetting: Arm forgetting factors in [0, 0.5], 6 values (paper "Gain").
        actuator_ilc_kp: Actuator learning gain on the position error [N/m].
        actuator_ilc_kd: Actuator learning gain on the velocity error [N s/m].
        actuator_ilc_forgetting: Actuator forgetting factor in [0, 0.5].
        q_filter_hz: Cut-off of the zero-phase Q-filter on the learned input [Hz]; 0 = off.
        q_filter_order: Butterworth order of the Q-filter (filtfilt doubles it).
        ilc_lead_steps: Samples by which the learning reads the error ahead of the input.
    """

    arm_kp: tuple[float, ...] = field(default=_vec(400.0))
    arm_kd: tuple[float, ...] = field(default=_vec(40.0))
    actuator_kp: float = 3000.0
    actuator_kd: float = 55.0
    arm_ilc_kp: tuple[float, ...] = field(default=_vec(400.0))
    arm_ilc_kd: tuple[float, ...] = field(default=_vec(40.0))
    arm_ilc_forgetting: tuple[float, ...] = field(default=_vec(0.0))
    actuator_ilc_kp: float = 3000.0
    actuator_ilc_kd: float = 55.0
    actuator_ilc_forgetting: float = 0.0
    q_filter_hz: float = 80.0
    q_filter_order: int = 2
    ilc_lead_steps: int = 5

    #: Gains read live (every control step of a puncture run, every learning iteration).
    LIVE: ClassVar[tuple[str, ...]] = ("arm_kp", "arm_kd", "actuator_kp", "actuator_kd")
    #: Gains that take effect at the next ILC update.
    NEXT_UPDATE: ClassVar[tuple[str, ...]] = (
        "arm_ilc_kp",
        "arm_ilc_kd",
        "arm_ilc_forgetting",
        "actuator_ilc_kp",
        "actuator_ilc_kd",
        "actuator_ilc_forgetting",
        "q_filter_hz",
        "q_filter_order",
        "ilc_lead_steps",
    )

    def __post_init__(self) -> None:
        for name in _LIMITS:
            object.__setattr__(self, name, _validate(name, getattr(self, name)))

    # --- construction -------------------------------------------------------------------

    @staticmethod
    def limits() -> dict[str, dict[str, Any]]:
        """Validated range of every gain: name -> {min, max, length, unit, integer, applies}.

        ``length`` is 6 for per-joint vectors (a scalar is broadcast) and 0 for scalars;
        ``applies`` is ``"live"`` or ``"next_update"``.
        """
        out: dict[str, dict[str, Any]] = {}
        for name, (lo, hi, length, unit) in _LIMITS.items():
            out[name] = {
                "min": lo,
                "max": hi,
                "length": length,
                "unit": unit,
                "integer": name in _INTEGER_FIELDS,
                "applies": "live" if name in Gains.LIVE else "next_update",
            }
        return out

    def replace(self, **overrides: Any) -> Gains:
        """A validated copy with some gains changed; unknown names raise InvalidInputError."""
        unknown = sorted(set(overrides) - set(_LIMITS))
        if unknown:
            raise InvalidInputError(
                f"unknown gain(s): {', '.join(unknown)}", unknown=unknown, known=sorted(_LIMITS)
            )
        return dataclasses.replace(self, **overrides)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Gains:
        """Gains from a (partial) mapping of names to values, over the defaults."""
        if not isinstance(data, Mapping):
            raise InvalidInputError("gains must be a mapping of names to values")
        return cls().replace(**dict(data))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (lists for per-joint vectors)."""
        out: dict[str, Any] = {}
        for name in _LIMITS:
            value = getattr(self, name)
            out[name] = list(value) if isinstance(value, tuple) else value
        return out

    # --- 7-vectors used by the loops ----------------------------------------------------

    def feedback_kp7(self) -> np.ndarray:
        """[arm_kp (6), actuator_kp], shape (7,)."""
        return np.array([*self.arm_kp, self.actuator_kp])

    def feedback_kd7(self) -> np.ndarray:
        """[arm_kd (6), actuator_kd], shape (7,)."""
        return np.array([*self.arm_kd, self.actuator_kd])

    def ilc_kp7(self) -> np.ndarray:
        """[arm_ilc_kp (6), actuator_ilc_kp], shape (7,)."""
        return np.array([*self.arm_ilc_kp, self.actuator_ilc_kp])

    def ilc_kd7(self) -> np.ndarray:
        """[arm_ilc_kd (6), actuator_ilc_kd], shape (7,)."""
        return np.array([*self.arm_ilc_kd, self.actuator_ilc_kd])

    def forgetting7(self) -> np.ndarray:
        """[arm_ilc_forgetting (6), actuator_ilc_forgetting], shape (7,)."""
        return np.array([*self.arm_ilc_forgetting, self.actuator_ilc_forgetting])


def _validate(name: str, value: Any) -> Any:
    lo, hi, length, unit = _LIMITS[name]
    if length:
        if isinstance(value, str) or not isinstance(value, Sequence | np.ndarray):
            values = [value] * length
        else:
            values = list(np.asarray(value, dtype=object).ravel())
            if len(values) != length:
                raise InvalidInputError(
                    f"gain {name} needs {length} values (or one), got {len(values)}",
                    field=name,
                    length=len(values),
                )
        return tuple(_scalar(name, v, lo, hi, unit) for v in values)
    if name in _INTEGER_FIELDS:
        f = _scalar(name, value, lo, hi, unit)
        if f != int(f):
            raise InvalidInputError(f"gain {name} must be a whole number, got {f:g}", field=name)
        return int(f)
    return _scalar(name, value, lo, hi, unit)


def _scalar(name: str, value: Any, lo: float, hi: float, unit: str) -> float:
    if isinstance(value, bool):
        raise InvalidInputError(f"gain {name} must be a number, got a boolean", field=name)
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise InvalidInputError(
            f"gain {name} must be a number, got {value!r}", field=name
        ) from None
    if not math.isfinite(f):
        raise InvalidInputError(f"gain {name} must be finite", field=name)
    if not lo <= f <= hi:
        raise InvalidInputError(
            f"gain {name} = {f:g} {unit} outside [{lo:g}, {hi:g}]",
            field=name,
            value=f,
            min=lo,
            max=hi,
        )
    return f
