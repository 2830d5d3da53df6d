"""bench.igtl_stream: its rows say plainly whether the stream rate meets the target (the real
measurement needs a server and runs in ``make bench``; tests/server/test_igtl.py counts the rate
of the same stream against a real server)."""

from __future__ import annotations

import time

import pyigtl

from bench import igtl_stream


def _result(rate: float | None) -> dict:
    return {
        "name": "igtl_stream",
        "runs": 3,
        "rate_hz": {"learning": [rate], "puncture": [100.0]},
        "rate_min_hz": rate,
        "lag_ms": {"p50": 0.8, "p99": 4.0, "max": 9.0, "n": 1200},
        "start_answer_ms": [12.0, 10.0, 11.0],
        "abort_answer_ms": 6.0,
        "outcomes": ["done", "done", "aborted"],
    }


def test_rows_say_whether_the_target_is_met() -> None:
    met = igtl_stream.rows(_result(37.9))
    assert met[0][1] == "37.9 Hz, meets" and met[0][2] == ">= 30 Hz"
    assert igtl_stream.rows(_result(29.1))[0][1] == "29.1 Hz, FALLS SHORT"
    assert igtl_stream.rows(_result(None))[0][1] == "n/a"
    assert igtl_stream.rows(_result(40.0))[2][1] == "11 ms / 6 ms"
    assert all(len(r) == 3 and all(isinstance(x, str) for x in r) for r in met)


class _Recorded:
    """What SlicerClient records, filled by hand: (receive time, message)."""

    def __init__(self, items: list) -> None:
        import threading

        self.messages = items
        self.lock = threading.Lock()


def test_rates_count_only_while_moving() -> None:
    t0 = time.monotonic()
    items = [(t0, pyigtl.StringMessage("learning", device_name="Workphase"))]
    items += [
        (t0 + 0.025 * i, pyigtl.TransformMessage(device_name="NeedleTipToRobot")) for i in range(41)
    ]  # 40 Hz over 1 s
    items += [(t0 + 1.0, pyigtl.StringMessage("inserting", device_name="Workphase"))]
    items += [
        (t0 + 1.0 + 0.01 * i, pyigtl.TransformMessage(device_name="NeedleTipToRobot"))
        for i in range(101)
    ]  # 100 Hz
    items += [(t0 + 2.0, pyigtl.StringMessage("done", device_name="Workphase"))]
    items += [
        (t0 + 2.0 + 1.0 * i, pyigtl.TransformMessage(device_name="NeedleTipToRobot"))
        for i in range(5)
    ]  # idle: not counted
    rates = igtl_stream._rates(_Recorded(items), 0)
    assert abs(rates["learning"] - 40.0) < 1e-6
    assert abs(rates["puncture"] - 100.0) < 1e-6
