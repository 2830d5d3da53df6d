"""Where a late tick's time went, from the controller thread's own scheduler accounting.

A tick of the paced puncture (``server.supervision.controller``) is late when it finishes
after its deadline. The tick began when the thread woke from its sleep (asked for the previous
deadline), so its busy window runs from that asked wake-up to the tick's end:

    window = woke_late + compute - slept,      late = woke_late + compute - period

(``slept``: what the tick slept on purpose, an abort's hand-off to the server)

and Linux says how the thread spent it (``/proc/thread-self/schedstat``: time on a CPU and
time runnable on a run queue; ``getrusage(RUSAGE_THREAD)``: page faults and context
switches):

* ``ran_ms``: on a CPU, the tick's own work;
* ``queued_ms``: runnable, waiting for a CPU (another real-time task, a kernel thread, an
  interrupt's softirq work, or an ordinary task inside the kernel that a non-preemptible
  kernel, ``CONFIG_PREEMPT_NONE``, lets finish its system call first);
* ``other_ms``: neither: blocked in the kernel (then ``voluntary_switches`` > 0: a page
  fault's I/O, a lock) or, with none of those, the virtual CPU itself not running (the
  hypervisor's steal: with ``CONFIG_PARAVIRT_TIME_ACCOUNTING`` a guest counts it in neither
  figure). The poll the thread sleeps in rounds its timeout up to a whole millisecond, so up
  to 1 ms of a window is that rounding.

Only Linux has these figures; elsewhere :class:`ThreadTimes` reads None and no breakdown is
kept (the late ticks are still counted).
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from typing import Any

__all__ = ["LateTicks", "ThreadTimes", "TimesSample"]


@dataclass(frozen=True)
class TimesSample:
    """The calling thread's accounting at one instant (cumulative since it started)."""

    ran_s: float
    queued_s: float
    minor_faults: int
    major_faults: int
    voluntary_switches: int
    involuntary_switches: int


class ThreadTimes:
    """Reads :class:`TimesSample` for the thread that calls :meth:`read` (Linux; ~10 us).

    The schedstat file is opened once, by the thread that will read it (``thread-self`` is
    resolved at open time), so :meth:`read` is one ``pread`` and one ``getrusage``.
    """

    def __init__(self) -> None:
        self._fd: int | None = None
        self._rusage: Any = None
        try:
            import resource

            who = getattr(resource, "RUSAGE_THREAD", None)
            if who is None:
                return
            self._fd = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
            self._rusage = (resource.getrusage, who)
        except (ImportError, OSError):
            self._fd = None

    @property
    def available(self) -> bool:
        return self._fd is not None

    def read(self) -> TimesSample | None:
        """Now, or None where the OS does not say."""
        if self._fd is None:
            return None
        try:
            ran_ns, queued_ns, _ = os.pread(self._fd, 128, 0).split()
            getrusage, who = self._rusage
            ru = getrusage(who)
        except (OSError, ValueError):
            return None
        return TimesSample(
            ran_s=int(ran_ns) * 1e-9,
            queued_s=int(queued_ns) * 1e-9,
            minor_faults=int(ru.ru_minflt),
            major_faults=int(ru.ru_majflt),
            voluntary_switches=int(ru.ru_nvcsw),
            involuntary_switches=int(ru.ru_nivcsw),
        )

    def close(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._fd)
            self._fd = None


def _breakdown(
    late_s: float,
    woke_late_s: float,
    compute_s: float,
    slept_s: float,
    before: TimesSample,
    after: TimesSample,
) -> dict[str, float]:
    ran = max(0.0, after.ran_s - before.ran_s)
    queued = max(0.0, after.queued_s - before.queued_s)
    window = woke_late_s + compute_s - slept_s
    return {
        "late_ms": 1e3 * late_s,
        "woke_late_ms": 1e3 * woke_late_s,
        "compute_ms": 1e3 * compute_s,
        "slept_ms": 1e3 * slept_s,
        "ran_ms": 1e3 * ran,
        "queued_ms": 1e3 * queued,
        "other_ms": 1e3 * max(0.0, window - ran - queued),
        "minor_faults": float(after.minor_faults - before.minor_faults),
        "major_faults": float(after.major_faults - before.major_faults),
        "voluntary_switches": float(after.voluntary_switches - before.voluntary_switches),
        "involuntary_switches": float(after.involuntary_switches - before.involuntary_switches),
    }


#: Keys of a breakdown (:meth:`LateTicks.to_dict`'s ``worst``, and ``total``: summed).
TOTAL_KEYS = (
    "late_ms",
    "woke_late_ms",
    "compute_ms",
    "slept_ms",
    "ran_ms",
    "queued_ms",
    "other_ms",
    "minor_faults",
    "major_faults",
    "voluntary_switches",
    "involuntary_switches",
)


@dataclass
class LateTicks:
    """The breakdown (module docstring) of the worst late tick, and of all of them summed."""

    worst: dict[str, float] | None = None
    count: int = 0
    total: dict[str, float] | None = None

    def add(
        self,
        late_s: float,
        woke_late_s: float,
        compute_s: float,
        before: TimesSample | None,
        after: TimesSample | None,
        slept_s: float = 0.0,
    ) -> None:
        """One late tick: ``late_s`` past its deadline, begun ``woke_late_s`` after its asked
        wake-up (0 when a command woke it early or it did not sleep), ``compute_s`` from its
        beginning to its end, of which it slept ``slept_s`` on purpose (an abort's hand-off:
        not counted in ``other_ms``); ``before`` read before the sleep that preceded it,
        ``after`` at its end (either None: not kept)."""
        if before is None or after is None:
            return
        b = _breakdown(late_s, max(0.0, woke_late_s), compute_s, slept_s, before, after)
        self.count += 1
        if self.total is None:
            self.total = {k: 0.0 for k in TOTAL_KEYS}
        for k in TOTAL_KEYS:
            self.total[k] += b[k]
        if self.worst is None or b["late_ms"] > self.worst["late_ms"]:
            self.worst = b

    def to_dict(self) -> dict[str, Any]:
        return {
            "count": self.count,
            "worst": None if self.worst is None else dict(self.worst),
            "total": None if self.total is None else dict(self.total),
        }
