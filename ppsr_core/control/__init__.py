"""Plant, dual-channel controllers, PD-type ILC, synchronizer and the simulated puncture.

- :mod:`.gains`: :class:`Gains` (paper mapping in its docstring), validated ``Gains.limits()``.
- :mod:`.plant`: :class:`PlantConfig`, :class:`Plant` (true dynamics, friction, disturbance).
- :mod:`.controllers`: :class:`DualChannelController` (computed torque + carriage PD).
- :mod:`.ilc`: :func:`learn`, :class:`IterationRecord`, :class:`LearningResult`.
- :mod:`.synchronizer`: :class:`Synchronizer`, :class:`SyncConfig`, :class:`CubicPath`,
  :class:`DelayLine`, :func:`needle_tip`.
- :mod:`.puncture`: :class:`PunctureRun` (step-wise, abortable), :class:`PunctureConfig`,
  :class:`PunctureResult`.
- :mod:`.workphase`: :class:`Workphase` and its transition table ``TRANSITIONS``.
- :mod:`.simulation`: :func:`simulate` -> :class:`SimulationResult` (``to_dict()`` is the
  ``ppsr simulate --json`` contract).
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
from ppsr_core.control.puncture import PunctureConfig, PunctureResult, PunctureRun
from ppsr_core.control.simulation import SimulationResult, patient_physiology, simulate
from ppsr_core.control.synchronizer import (
    CubicPath,
    DelayLine,
    SyncConfig,
    Synchronizer,
    needle_tip,
)
from ppsr_core.control.workphase import TRANSITIONS, Workphase

__all__ = [
    "BatchFrameFK",
    "CubicPath",
    "DelayLine",
    "DivergenceGuard",
    "DualChannelController",
    "Gains",
    "IterationRecord",
    "LearningResult",
    "Plant",
    "PlantConfig",
    "PunctureConfig",
    "PunctureResult",
    "PunctureRun",
    "SimulationResult",
    "SyncConfig",
    "Synchronizer",
    "TRANSITIONS",
    "Trajectory",
    "Workphase",
    "ilc_update",
    "learn",
    "needle_tip",
    "patient_physiology",
    "simulate",
]
