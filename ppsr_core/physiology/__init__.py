"""Physiology: breathing, heartbeat, the motion of the skin marker M2 and the focus.

Re-exports the public names of the submodules:

- :mod:`.breathing`: :class:`BreathingModel` (Lujan model as the fraction of inhalation).
- :mod:`.irregular`: :class:`IrregularBreathing` (seeded patient-like breathing: varying period
  and depth around a stable end-exhale level, drift, sighs, pauses).
- :mod:`.trace`: :class:`BreathingTrace` (a validated recording, CSV), :class:`RecordedBreathing`
  (it replayed as a breathing model), :func:`trace_to_csv`, :func:`make_example_trace`.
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
from ppsr_core.physiology.trace import (
    BreathingTrace,
    RecordedBreathing,
    make_example_trace,
    trace_to_csv,
)

__all__ = [
    "Breathing",
    "BreathingModel",
    "BreathingTrace",
    "HeartbeatModel",
    "IrregularBreathing",
    "LaserSensor",
    "MotionPoints",
    "PeakDetector",
    "PeakEvent",
    "Physiology",
    "QualityStatus",
    "RecordedBreathing",
    "SensorTrace",
    "SignalQuality",
    "SignalQualityMonitor",
    "detect_peaks",
    "make_example_trace",
    "trace_to_csv",
]
