"""The breathing plot's logic (:class:`BreathingHistory`) on synthetic snapshots, and the
plot widget's rate bound and data on a real ViserServer."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

from server.viewer.breathing_plot import BreathingHistory, BreathingPlot, sync_state_text

LASER_HZ = 100.0
WINDOW_S = 0.5  # what the controller sends with every frame


@dataclass
class Snap:
    run_id: str | None
    t_s: float
    depth_m: float = 0.0
    breathing_signal: Any = None
    errors: Any = field(default_factory=dict)
    synchronizer: str | None = "adaptive"
    sync_state: str | None = None
    breathing_fraction: float | None = None
    period_estimate_s: float | None = None


def laser(t: np.ndarray) -> np.ndarray:
    return 0.006 * np.sin(math.pi * t / 4.0) ** 4  # [m]


def snap(run: str, t_s: float, **signal: Any) -> Snap:
    """A snapshot at ``t_s`` with the laser samples of the last 0.5 s, as published."""
    times = np.arange(0.0, t_s + 1e-9, 1.0 / LASER_HZ)
    times = times[times > t_s - WINDOW_S]
    sig = {
        "laser_t_s": tuple(times),
        "laser_m": tuple(laser(times)),
        "peaks_t_s": tuple(p for p in (4.0, 8.0, 12.0) if p <= t_s - 0.9),
        "trigger_s": None,
        "needle_start_s": None,
        "insertion_end_s": None,
        **signal,
    }
    depth = 0.0 if sig["needle_start_s"] is None else 0.01 * max(0.0, t_s - sig["needle_start_s"])
    errors = {"m2_axis_error_mm": 0.3, "tip_error_mm": 0.5 + 0.01 * t_s}
    return Snap(run, t_s, depth, MappingProxyType(sig), errors)


def test_windows_of_every_third_frame_join_into_one_trace_without_duplicates():
    h = BreathingHistory()
    for k in range(1, 600):  # the dashboard reads every ~3rd frame of a 100 Hz controller
        h.add(snap("a", k * 0.033))
    t = np.array([p[0] for p in h.laser])
    assert np.all(np.diff(t) > 0)  # no duplicates, in order
    assert abs(np.diff(t).max() - 0.01) < 1e-9  # no gap
    np.testing.assert_allclose([p[1] for p in h.laser], 1e3 * laser(t))  # shown in mm
    assert h.peaks_s == [4.0, 8.0, 12.0]  # each peak once, though every frame repeats it


def test_history_keeps_30_s_and_restarts_with_a_new_run():
    h = BreathingHistory(window_s=30.0)
    for k in range(1, 1300):
        h.add(snap("a", k * 0.033))
    t0, t1 = h.span()
    assert 29.9 <= t1 - t0 <= 30.01 and t1 > 42.0
    assert all(p >= t0 for p in h.peaks_s)
    version = h.version
    h.add(snap("b", 0.2))
    assert h.run_id == "b" and h.span()[0] >= 0.0 and h.span()[1] <= 0.2 + 1e-9
    assert h.version > version
    assert not h.add(Snap("b", 0.3))  # no signal (learning): nothing new to plot


def test_arrays_mark_peaks_trigger_delay_window_and_insertion():
    h = BreathingHistory()
    for k in range(1, 500):
        t = k * 0.033
        marks = {"trigger_s": 8.0, "needle_start_s": 10.0} if t > 9.0 else {}
        if t > 9.0 and t > 14.0:
            marks["insertion_end_s"] = 14.0
        h.add(snap("a", t, **marks))
    a = h.arrays(max_points=600)
    t = a["t_s"]
    assert len(t) <= 600 and np.all(np.diff(t) > 0)
    for key in ("laser_mm", "depth_mm", "m2_axis_error_mm", "tip_error_mm"):
        assert a[key].shape == t.shape
    assert np.isfinite(a["laser_mm"]).mean() > 0.95
    peaks = t[np.isfinite(a["peaks_mm"])]
    assert len(peaks) == 3 and np.all(np.abs(peaks - [4.0, 8.0, 12.0]) < 0.05)
    assert np.isfinite(a["trigger_mm"]).sum() == 1
    assert abs(t[np.isfinite(a["trigger_mm"])][0] - 8.0) < 0.05
    delay = t[np.isfinite(a["delay"])]
    assert delay.min() >= 8.0 and delay.max() <= 10.0 and delay.max() > 9.9
    inserting = t[np.isfinite(a["insertion"])]
    assert inserting.min() >= 10.0 and inserting.max() <= 14.0
    assert np.nanmax(a["depth_mm"]) > 30.0


def test_a_laser_dropout_stays_a_gap():
    h = BreathingHistory()
    for k in range(1, 400):
        s = snap("a", k * 0.033)
        if 5.0 < s.t_s < 7.0:  # the controller sends only valid samples: none here
            s.breathing_signal = MappingProxyType(
                {**s.breathing_signal, "laser_t_s": (), "laser_m": ()}
            )
        h.add(s)
    a = h.arrays()
    gap = (a["t_s"] > 5.2) & (a["t_s"] < 6.2)
    assert gap.any() and np.isnan(a["laser_mm"][gap]).all()


def test_sync_state_in_words():
    s = Snap("a", 1.0, sync_state="waiting_normal_breath", breathing_fraction=0.42)
    s.period_estimate_s = 4.0
    assert (
        sync_state_text(s) == "adaptive · waiting for a normal breath · phase 0.42 · period 4.00 s"
    )
    assert sync_state_text(Snap(None, 0.0, synchronizer=None)) == "–"


def test_plot_sends_at_most_its_rate_and_only_news(runtime):
    plot = BreathingPlot(runtime.server, max_rate_hz=10.0)
    sent = 0
    for k in range(1, 301):  # 10 s of 30 Hz render ticks
        sent += plot.update(snap("a", k * 0.033), now_s=k / 30.0)
    assert 95 <= sent <= 101
    plot.update(snap("a", 300 * 0.033), now_s=100.0)  # the last tick's news, now due
    assert not plot.update(snap("a", 300 * 0.033), now_s=101.0)  # nothing new
    x, laser_mm, *_ = plot.signal.data
    assert len(x) > 100 and np.isfinite(laser_mm).sum() > 100
    assert "adaptive" in plot.sync.content


def test_what_is_sent_to_uplot_holds_no_nan(runtime):
    # uPlot draws a NaN as a value (one at the start and the whole series is gone): lines are
    # bridged, marks and intervals sent as 0/1 on the band scale.
    plot = BreathingPlot(runtime.server, max_rate_hz=10.0)
    h = BreathingHistory()
    for k in range(1, 500):
        t = k * 0.033
        marks = {"trigger_s": 8.0, "needle_start_s": 10.0} if t > 9.0 else {}
        if t > 14.0:
            marks["insertion_end_s"] = 14.0
        s = snap("a", t, **marks)
        if 5.0 < s.t_s < 7.0:  # a laser dropout
            s.breathing_signal = MappingProxyType(
                {**s.breathing_signal, "laser_t_s": (), "laser_m": ()}
            )
        h.add(s)
        plot.update(s, now_s=k / 30.0)
    a = h.arrays()
    assert np.isnan(a["laser_mm"]).any()  # the history keeps its gap ...
    x, laser, peaks, trigger, depth, delay, insertion = plot.signal.data
    for series in (laser, peaks, trigger, depth, delay, insertion):
        assert np.isfinite(series).all()  # ... the chart gets none
    for series in (peaks, trigger, delay, insertion):
        assert set(np.unique(series)) <= {0.0, 1.0}
    assert (trigger == 1.0).sum() == 1 and (peaks == 1.0).sum() >= 1
    assert (insertion == 1.0).any() and (delay == 1.0).any()
    # the gap is bridged by a straight line between its two ends
    gap = (x > 5.2) & (x < 6.2)
    inside = laser[gap]
    assert np.all(np.diff(inside) * np.sign(inside[-1] - inside[0]) >= -1e-9)
