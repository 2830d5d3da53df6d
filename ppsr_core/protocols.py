"""The seams between the domain's parts, as Protocols a type checker holds.

What :class:`~ppsr_core.control.puncture.PunctureRun` (and the viewer) need from the robot, a
plan, the patient and the laser. The real classes satisfy them (``PPSRRobot``,
``planning.Plan``, ``physiology.Physiology``, ``physiology.sensor.LaserSensor``); so do the
test doubles that wrap them (a noisy sensor, a recorded patient). Protocols rather than the
classes: ``ppsr_core.control`` does not import the planner or the physiology at module level.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

__all__ = ["PhysiologyLike", "PlanLike", "PlanSpecLike", "RobotLike", "SensorLike"]


class RobotLike(Protocol):
    """The robot: its pinocchio model and the limits of its 7 joints (6 arm + carriage)."""

    @property
    def model(self) -> Any:
        """The pinocchio model (frames ``needle_tip``, ``needle_guide``)."""

    @property
    def lower(self) -> np.ndarray:
        """Lower joint limits, shape (7,) [rad], [m]."""

    @property
    def upper(self) -> np.ndarray:
        """Upper joint limits, shape (7,) [rad], [m]."""

    @property
    def velocity_limit(self) -> np.ndarray:
        """Joint velocity limits, shape (7,) [rad/s], [m/s]."""

    @property
    def stroke_m(self) -> float:
        """Carriage travel [m]."""

    @property
    def q_home(self) -> np.ndarray:
        """Home configuration, shape (7,)."""

    def crba(self, q: Any, /) -> np.ndarray:
        """Joint-space mass matrix M(q), shape (7, 7)."""
        ...

    def needle_axis(self, q: Any, /) -> tuple[np.ndarray, np.ndarray]:
        """(guide origin (3,), needle direction (3,)) at q [m]."""
        ...

    def tip_position(self, q: Any, /) -> np.ndarray:
        """Needle tip at q, shape (3,) [m]."""
        ...


class PhysiologyLike(Protocol):
    """The patient: where the skin marker M2 and the focus are, and the skin height."""

    @property
    def breathing(self) -> Any:
        """The breathing model (``period_s``; a recorded patient has ``inhalation_peaks_s``)."""

    def focus(self, t_s: np.ndarray, /) -> np.ndarray:
        """Focus positions at instants ``t_s`` (M,), shape (M, 3) [m]."""
        ...

    def skin_marker(self, t_s: np.ndarray, /) -> np.ndarray:
        """M2 positions at instants ``t_s`` (M,), shape (M, 3) [m]."""
        ...

    def skin_height(self, t_s: Any, /) -> Any:
        """What the laser sees at instants ``t_s`` (M,), shape (M,) [m] (a float for one)."""
        ...


class SensorLike(Protocol):
    """The laser: samples a signal over a time window, with its own latency."""

    @property
    def latency_s(self) -> float:
        """Delay between the physical signal and the reading [s]."""

    def sample(self, signal: Callable[[Any], Any], t0_s: float, t1_s: float, /) -> Any:
        """Readings in ``[t0_s, t1_s)``: an object with ``t_s``, ``value_m`` and ``valid``."""
        ...


class PlanSpecLike(Protocol):
    """What a run reads from the plan's inputs."""

    @property
    def points(self) -> Any:
        """The four CT points (``MotionPoints``) [m]."""

    @property
    def standoff_m(self) -> float:
        """Guide exit to skin [m]."""

    @property
    def t_phys_offset_s(self) -> float:
        """``t_phys = t_plan + offset`` (``docs/timing.md``) [s]."""

    def physiology(self) -> Any:
        """The plan's own patient (regular breathing)."""
        ...


class PlanLike(Protocol):
    """A built plan: the desired trajectories on the planning clock (``planning.Plan``)."""

    @property
    def spec(self) -> Any:
        """The inputs (a :class:`PlanSpecLike`, ``planning.PlanSpec``)."""

    @property
    def t(self) -> np.ndarray:
        """Planning-clock instants, shape (N,) [s]."""

    @property
    def q_d(self) -> np.ndarray:
        """Desired joints, shape (N, 7)."""

    @property
    def skin_to_focus_m(self) -> np.ndarray | Sequence[float]:
        """``|focus - M2|`` along the plan, shape (N,) [m]."""


if TYPE_CHECKING:  # the real classes satisfy the protocols (held by the type checker)
    from ppsr_core.physiology import Physiology
    from ppsr_core.physiology.sensor import LaserSensor
    from ppsr_core.planning import Plan, PlanSpec
    from ppsr_core.robot import PPSRRobot

    def _conforms(r: PPSRRobot, p: Plan, s: PlanSpec, ph: Physiology, ls: LaserSensor) -> None:
        _r: RobotLike = r
        _p: PlanLike = p
        _s: PlanSpecLike = s
        _ph: PhysiologyLike = ph
        _ls: SensorLike = ls
