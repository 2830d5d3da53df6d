"""Physiology: breathing, heartbeat, the motion of the skin marker M2 and the focus.

Re-exports the public names of the submodules:

- :mod:`.breathing`: :class:`BreathingModel` (Lujan model as the fraction of inhalation).
- :mod:`.irregular`: :class:`IrregularBreathing` (seeded cycle-to-cycle variation, drift).
- :mod:`.heartbeat`: :class:`HeartbeatModel` (human 70 bpm / pig 96 bpm presets).
- :mod:`.motion`: :class:`MotionPoints`, :class:`Physiology`.

Times in seconds, positions in metres; every function is vectorised over ``t``.
"""

from ppsr_core.physiology.breathing import Breathing, BreathingModel
from ppsr_core.physiology.heartbeat import HeartbeatModel
from ppsr_core.physiology.irregular import IrregularBreathing
from ppsr_core.physiology.motion import MotionPoints, Physiology

__all__ = [
    "Breathing",
    "BreathingModel",
    "HeartbeatModel",
    "IrregularBreathing",
    "MotionPoints",
    "Physiology",
]
