"""Physiology: breathing, heartbeat, the motion of the skin marker M2 and the focus.

Re-exports the public names of the submodules:

- :mod:`.breathing`: :class:`BreathingModel` (Lujan model as the fraction of inhalation).
- :mod:`.irregular`: :class:`IrregularBreathing` (seeded cycle-to-cycle variation, drift).
- :mod:`.heartbeat`: :class:`HeartbeatModel` (human 70 bpm / pig 96 bpm presets).
- :mod:`.motion`: :class:`MotionPoints`, :class:`Physiology`.
- :mod:`.sensor`: :class:`LaserSensor`, :class:`SensorTrace`.
- :mod:`.quality`: :class:`SignalQualityMonitor`, :class:`SignalQuality`,
  :class:`QualityStatus` (figures a safety interlock checks).
- :mod:`.peaks`: :func:`detect_peaks` (offline), :class:`PeakDetector` (online), :class:`PeakEvent`.

Times in seconds, positions in metres; every function is vectorised over ``t``.
"""

from ppsr_core.physiology.breathing import Breathing, BreathingModel
from ppsr_core.physiology.heartbeat import HeartbeatModel
from ppsr_core.physiology.irregular import IrregularBreathing
from ppsr_core.physiology.motion import MotionPoints, Physiology
from ppsr_core.physiology.peaks import PeakDetector, PeakEvent, detect_peaks
from ppsr_core.physiology.quality import QualityStatus, SignalQuality, SignalQualityMonitor
from ppsr_core.physiology.sensor import LaserSensor, SensorTrace

__all__ = [
    "Breathing",
    "BreathingModel",
    "HeartbeatModel",
    "IrregularBreathing",
    "LaserSensor",
    "MotionPoints",
    "PeakDetector",
    "PeakEvent",
    "Physiology",
    "QualityStatus",
    "SensorTrace",
    "SignalQuality",
    "SignalQualityMonitor",
    "detect_peaks",
]
