"""Plant, dual-channel controllers, PD-type ILC, synchronizer and the simulated puncture.

- :mod:`.gains`: :class:`Gains` (paper mapping in its docstring), validated ``Gains.limits()``.
- :mod:`.plant`: :class:`PlantConfig`, :class:`Plant` (true dynamics, friction, disturbance).
- :mod:`.controllers`: :class:`DualChannelController` (computed torque + carriage PD).
- :mod:`.ilc`: :func:`learn`, :class:`IterationRecord`, :class:`LearningResult`.
"""

from ppsr_core.control.controllers import DualChannelController
from ppsr_core.control.gains import Gains
from ppsr_core.control.ilc import (
    DivergenceGuard,
    IterationRecord,
    LearningResult,
    Trajectory,
    ilc_update,
    learn,
)
from ppsr_core.control.kinematics import BatchFrameFK
from ppsr_core.control.plant import Plant, PlantConfig

__all__ = [
    "BatchFrameFK",
    "DivergenceGuard",
    "DualChannelController",
    "Gains",
    "IterationRecord",
    "LearningResult",
    "Plant",
    "PlantConfig",
    "Trajectory",
    "ilc_update",
    "learn",
]
