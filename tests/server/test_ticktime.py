"""Where a late tick's time went (server/supervision/ticktime.py): the thread's own accounting
and the breakdown arithmetic. The controller's use of it is tested in test_controller."""

from __future__ import annotations

import sys
import threading
import time

import pytest

from server.schemas import LateTicksPublic
from server.supervision.ticktime import TOTAL_KEYS, LateTicks, ThreadTimes, TimesSample

linux_only = pytest.mark.skipif(sys.platform != "linux", reason="Linux scheduler accounting")


def _sample(ran: float, queued: float, minor: int = 0, vol: int = 0) -> TimesSample:
    return TimesSample(ran, queued, minor, 0, vol, 0)


@linux_only
def test_thread_times_tell_running_from_sleeping() -> None:
    times = ThreadTimes()
    try:
        assert times.available
        a = times.read()
        end = time.perf_counter() + 0.05
        while time.perf_counter() < end:  # 50 ms on a CPU
            pass
        b = times.read()
        time.sleep(0.05)  # 50 ms neither running nor runnable
        c = times.read()
        assert a is not None and b is not None and c is not None
        assert 0.03 < b.ran_s - a.ran_s < 0.2
        assert c.ran_s - b.ran_s < 0.02  # the sleep is not counted as running
        assert c.voluntary_switches > b.voluntary_switches  # sleeping is a voluntary switch
        assert b.queued_s >= a.queued_s >= 0.0
    finally:
        times.close()
    assert times.read() is None  # closed: nothing more to read


@linux_only
def test_thread_times_are_the_reading_threads_own() -> None:
    times = ThreadTimes()
    done = threading.Event()

    def burn() -> None:  # another thread's CPU time must not show in this one's
        end = time.perf_counter() + 0.1
        while time.perf_counter() < end:
            pass
        done.set()

    try:
        a = times.read()
        threading.Thread(target=burn).start()
        done.wait(5.0)
        b = times.read()
        assert a is not None and b is not None
        assert b.ran_s - a.ran_s < 0.05
    finally:
        times.close()


def test_a_late_tick_is_broken_down_into_ran_queued_and_other() -> None:
    late = LateTicks()
    # asked to wake at W; woke 2 ms late, computed 14 ms, slept 1 ms of it on purpose:
    # a 15 ms window, 4 ms on a CPU, 3 ms queued, so 8 ms neither
    late.add(0.006, 0.002, 0.014, _sample(1.0, 0.5, 10, 3), _sample(1.004, 0.503, 12, 4), 0.001)
    d = late.to_dict()
    assert d["count"] == 1
    w = d["worst"]
    assert w["late_ms"] == pytest.approx(6.0)
    assert w["woke_late_ms"] == pytest.approx(2.0)
    assert w["compute_ms"] == pytest.approx(14.0)
    assert w["slept_ms"] == pytest.approx(1.0)
    assert w["ran_ms"] == pytest.approx(4.0)
    assert w["queued_ms"] == pytest.approx(3.0)
    assert w["other_ms"] == pytest.approx(8.0)
    assert (w["minor_faults"], w["voluntary_switches"]) == (2.0, 1.0)
    assert set(d["total"]) == set(TOTAL_KEYS) == set(w)
    # and it is what GET /supervision's controller.late_ticks says, field for field
    wire = LateTicksPublic.model_validate(d).model_dump()
    assert wire == d


def test_the_worst_is_kept_and_every_late_tick_summed() -> None:
    late = LateTicks()
    late.add(0.003, 0.0, 0.013, _sample(0.0, 0.0), _sample(0.013, 0.0))
    late.add(0.020, -0.004, 0.030, _sample(1.0, 0.0), _sample(1.005, 0.0))  # woken early: 0
    late.add(0.001, 0.0, 0.011, _sample(2.0, 0.0), _sample(2.011, 0.0))
    d = late.to_dict()
    assert d["count"] == 3
    assert d["worst"]["late_ms"] == pytest.approx(20.0)
    assert d["worst"]["woke_late_ms"] == 0.0
    assert d["worst"]["other_ms"] == pytest.approx(25.0)
    assert d["total"]["late_ms"] == pytest.approx(24.0)
    assert d["total"]["ran_ms"] == pytest.approx(13.0 + 5.0 + 11.0)
    # no accounting (not Linux): the tick is not broken down
    late.add(0.5, 0.0, 0.51, None, _sample(3.0, 0.0))
    assert late.to_dict()["count"] == 3


def test_nothing_is_reported_before_a_late_tick() -> None:
    assert LateTicks().to_dict() == {"count": 0, "worst": None, "total": None}
