"""Laser sensor, signal quality and wave-peak detection (ppsr_core.physiology)."""

from __future__ import annotations

import numpy as np
import pytest

from ppsr_core.errors import InvalidInputError, SensorFaultError
from ppsr_core.physiology import (
    BreathingModel,
    HeartbeatModel,
    IrregularBreathing,
    LaserSensor,
    MotionPoints,
    PeakDetector,
    Physiology,
    SensorTrace,
    SignalQualityMonitor,
    detect_peaks,
)

RATE_HZ = 100.0
SAMPLE_PERIOD_S = 1.0 / RATE_HZ


def points(skin_travel_mm: float) -> MotionPoints:
    """M2 moving ``skin_travel_mm`` anterior (z), the focus 15 mm cranio-caudal."""
    m2 = np.array([0.25, 0.26, 0.30])
    focus = m2 + [0.05, 0.05, -0.09]
    return MotionPoints(m2, m2 + [0, 0, skin_travel_mm * 1e-3], focus, focus + [0.015, 0, 0.003])


def sine(t: np.ndarray) -> np.ndarray:
    return 1e-3 * np.sin(2 * np.pi * 0.3 * t)


def zero(t: np.ndarray) -> np.ndarray:
    return np.zeros_like(t)


# --- sampling ---------------------------------------------------------------------------------


class TestLaserSensor:
    def test_grid_and_latency_without_noise(self) -> None:
        sensor = LaserSensor(rate_hz=50.0, noise_std_mm=0.0, latency_s=0.03)
        trace = sensor.sample(sine, 0.01, 2.0)
        np.testing.assert_allclose(trace.t_s, np.arange(1, 100) / 50.0)
        np.testing.assert_allclose(trace.value_m, sine(trace.t_s - 0.03), atol=1e-18)
        assert trace.valid.all() and trace.rate_hz == 50.0 and trace.latency_s == 0.03

    def test_noise_level_and_determinism(self) -> None:
        sensor = LaserSensor(noise_std_mm=0.1, seed=4)
        a = sensor.sample(zero, 0.0, 300.0)
        assert np.std(a.value_m) == pytest.approx(1e-4, rel=0.03)
        assert abs(np.mean(a.value_m)) < 3e-6
        b = LaserSensor(noise_std_mm=0.1, seed=4).sample(zero, 0.0, 300.0)
        c = LaserSensor(noise_std_mm=0.1, seed=5).sample(zero, 0.0, 300.0)
        np.testing.assert_array_equal(a.value_m, b.value_m)
        assert np.corrcoef(a.value_m, c.value_m)[0, 1] < 0.05

    def test_chunked_sampling_equals_one_call(self) -> None:
        sensor = LaserSensor(seed=2, dropouts=[(3.0, 3.5)], dropout_rate_hz=0.5, dropout_mean_s=0.3)
        whole = sensor.sample(sine, -1.0, 250.0)
        edges = [-1.0, 3.2, 3.2, 47.123, 101.0, 250.0]
        parts = [sensor.sample(sine, a, b) for a, b in zip(edges[:-1], edges[1:], strict=True)]
        for name in ("t_s", "value_m", "valid"):
            np.testing.assert_array_equal(
                np.concatenate([getattr(p, name) for p in parts]), getattr(whole, name)
            )
        assert len(parts[1]) == 0

    def test_explicit_dropouts_are_honoured_and_held(self) -> None:
        sensor = LaserSensor(noise_std_mm=0.05, dropouts=[(1.0, 1.5), (4.0, 4.25)])
        trace = sensor.sample(sine, 0.0, 6.0)
        inside = ((trace.t_s >= 1.0) & (trace.t_s < 1.5)) | (
            (trace.t_s >= 4.0) & (trace.t_s < 4.25)
        )
        np.testing.assert_array_equal(trace.valid, ~inside)
        assert np.all(np.isfinite(trace.value_m))
        i_before = np.flatnonzero(trace.t_s < 1.0)[-1]
        np.testing.assert_array_equal(
            trace.value_m[inside & (trace.t_s < 2)], trace.value_m[i_before]
        )
        assert trace.longest_dropout_s == pytest.approx(0.5)
        assert trace.valid_fraction == pytest.approx(1.0 - 75 / 600)
        # A trace that starts inside a dropout holds the last good reading before it.
        late = sensor.sample(sine, 1.2, 2.0)
        assert not late.valid[0]
        assert late.value_m[0] == trace.value_m[i_before]

    def test_random_dropouts(self) -> None:
        sensor = LaserSensor(seed=3, dropout_rate_hz=0.1, dropout_mean_s=0.2)
        trace = sensor.sample(zero, 0.0, 3000.0)
        expected = 1.0 - np.exp(-0.1 * 0.2)  # fraction of time covered by a Poisson process
        assert 1.0 - trace.valid_fraction == pytest.approx(expected, rel=0.15)
        assert 0.0 < trace.longest_dropout_s <= 2.0 + SAMPLE_PERIOD_S
        assert np.all(np.isfinite(trace.value_m))
        other = LaserSensor(seed=4, dropout_rate_hz=0.1, dropout_mean_s=0.2).sample(zero, 0, 3000)
        assert not np.array_equal(trace.valid, other.valid)

    def test_empty_range(self) -> None:
        trace = LaserSensor().sample(sine, 2.0, 2.0)
        assert len(trace) == 0 and trace.valid_fraction == 0.0 and trace.longest_dropout_s == 0.0

    def test_trace_arrays_are_read_only(self) -> None:
        trace = LaserSensor().sample(sine, 0.0, 1.0)
        with pytest.raises(ValueError):
            trace.value_m[0] = 1.0
        with pytest.raises(ValueError):
            trace.valid[0] = False

    @pytest.mark.parametrize(
        "kwargs",
        [
            {"rate_hz": 0.0},
            {"rate_hz": -100.0},
            {"rate_hz": float("nan")},
            {"noise_std_mm": -0.1},
            {"noise_std_mm": float("inf")},
            {"latency_s": -0.01},
            {"seed": -1},
            {"dropouts": [(2.0, 1.0)]},
            {"dropouts": [(1.0, float("nan"))]},
            {"dropouts": [(1.0, 2.0, 3.0)]},
            {"dropouts": 5},
            {"dropout_rate_hz": -1.0},
            {"dropout_mean_s": 0.0},
        ],
    )
    def test_bad_parameters_raise(self, kwargs: dict) -> None:
        with pytest.raises(InvalidInputError):
            LaserSensor(**kwargs)

    @pytest.mark.parametrize(
        "fn",
        [
            lambda t: np.full_like(t, np.nan),
            lambda t: np.zeros(3),
            lambda t: None,
            lambda t: 1 / 0,
        ],
    )
    def test_bad_signal_raises(self, fn) -> None:
        with pytest.raises(InvalidInputError):
            LaserSensor().sample(fn, 0.0, 1.0)

    def test_bad_times_raise(self) -> None:
        with pytest.raises(InvalidInputError):
            LaserSensor().sample(sine, 2.0, 1.0)
        with pytest.raises(InvalidInputError):
            LaserSensor().sample(sine, 0.0, float("inf"))

    def test_trace_validation(self) -> None:
        t = np.arange(5) * 0.01
        with pytest.raises(InvalidInputError):
            SensorTrace(t, np.zeros(4), np.ones(5, bool))
        with pytest.raises(InvalidInputError):
            SensorTrace(t, np.zeros(5), np.ones(5))
        with pytest.raises(InvalidInputError):
            SensorTrace(t[::-1], np.zeros(5), np.ones(5, bool))
        with pytest.raises(InvalidInputError):
            SensorTrace(t, np.full(5, np.nan), np.ones(5, bool))
        assert SensorTrace(t, np.zeros(5), np.ones(5, bool)).rate_hz == pytest.approx(100.0)


# --- signal quality ---------------------------------------------------------------------------


class TestSignalQuality:
    def test_figures_on_a_breathing_trace(self) -> None:
        ph = Physiology(points(6.0), heartbeat=HeartbeatModel.human())
        sensor = LaserSensor(noise_std_mm=0.1, dropouts=[(10.0, 12.0)])
        q = sensor.sample(ph.skin_height, 0.0, 20.0).quality(window_s=1.0)
        good = q.t_s > 2.0
        clean = good & ((q.t_s < 10.0) | (q.t_s > 13.5))
        np.testing.assert_allclose(q.noise_std_m[clean], 1e-4, rtol=0.35)
        assert np.median(q.noise_std_m[clean]) == pytest.approx(1e-4, rel=0.1)
        np.testing.assert_allclose(q.valid_fraction[clean], 1.0)
        i = int(np.searchsorted(q.t_s, 11.5))
        assert q.valid_fraction[i] == 0.0
        assert q.dropout_s[i] == pytest.approx(1.5 + SAMPLE_PERIOD_S, abs=1e-9)
        ok = q.is_ok(min_valid_fraction=0.8, max_noise_std_mm=0.3, max_dropout_s=0.5)
        assert ok[clean].all() and not ok[i]
        with pytest.raises(SensorFaultError) as info:
            q.require_ok(max_dropout_s=0.5)
        assert 10.0 < info.value.details["t_s"] < 10.6

    def test_streaming_monitor_matches_trace(self) -> None:
        sensor = LaserSensor(seed=1, dropout_rate_hz=0.5, dropout_mean_s=0.2)
        trace = sensor.sample(sine, 0.0, 30.0)
        q = trace.quality(window_s=0.5)
        monitor = SignalQualityMonitor(window_s=0.5)
        for k in range(len(trace)):
            status = monitor.update(trace.t_s[k], trace.value_m[k], trace.valid[k])
        assert status.valid_fraction == q.valid_fraction[-1]
        assert status.noise_std_m == q.noise_std_m[-1]
        assert monitor.status is status

    def test_noise_grows_with_sensor_noise(self) -> None:
        quiet = LaserSensor(noise_std_mm=0.05).sample(sine, 0, 10).quality().noise_std_m[-1]
        loud = LaserSensor(noise_std_mm=0.5).sample(sine, 0, 10).quality().noise_std_m[-1]
        assert loud / quiet == pytest.approx(10.0, rel=0.2)

    def test_monitor_rejects_bad_samples(self) -> None:
        monitor = SignalQualityMonitor()
        monitor.update(1.0, 0.0, True)
        with pytest.raises(InvalidInputError):
            monitor.update(1.0, 0.0, True)
        with pytest.raises(InvalidInputError):
            monitor.update(2.0, float("nan"), True)
        with pytest.raises(InvalidInputError):
            SignalQualityMonitor(window_s=0.0)


# --- peak detection ---------------------------------------------------------------------------


def match(found: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Errors found - truth; asserts a one-to-one match (no missed, no false peaks)."""
    assert found.size == truth.size, (found, truth)
    errors = found - truth
    assert np.all(np.abs(errors) < 0.25), errors
    return errors


# The irregular scenarios hold the end-exhale level steady (end_exhale_sd 0): a level that
# changes across the exhalation makes the peak asymmetric, which the parabola fit times a few
# ms late or early (measured separately in test_patient_like_breathing_bias).
STEADY = {"end_exhale_sd": 0.0}

SCENARIOS = {
    # name: (physiology, ground-truth peak function)
    "paper_regular_n2": lambda: Physiology(points(115.0), BreathingModel(exponent_n=2)),
    "clinical_regular_n4_heartbeat": lambda: Physiology(
        points(6.0), BreathingModel(exponent_n=4), heartbeat=HeartbeatModel.human()
    ),
    "irregular_seed0_n2": lambda: Physiology(
        points(6.0), IrregularBreathing(0, duration_s=200, **STEADY)
    ),
    "irregular_seed1_n4_heartbeat": lambda: Physiology(
        points(6.0),
        IrregularBreathing(1, exponent_n=4, duration_s=200, **STEADY),
        heartbeat=HeartbeatModel.human(),
    ),
    "irregular_seed2_n2_10mm": lambda: Physiology(
        points(10.0), IrregularBreathing(2, duration_s=200, **STEADY)
    ),
}


def scenario_trace(name: str, duration_s: float = 120.0, **sensor_kwargs):
    ph = SCENARIOS[name]()
    sensor = LaserSensor(**{"noise_std_mm": 0.1, "latency_s": 0.02, "seed": 7, **sensor_kwargs})
    trace = sensor.sample(ph.skin_height, 0.0, duration_s)
    return ph, trace


def truth_between(ph: Physiology, t0: float, t1: float) -> np.ndarray:
    return ph.breathing.inhalation_peaks(t0, t1)


class TestDetectPeaks:
    @pytest.mark.parametrize("name", sorted(SCENARIOS))
    def test_peak_times_within_one_sample(self, name: str) -> None:
        ph, trace = scenario_trace(name)
        found = detect_peaks(trace.t_s, trace.value_m, trace.valid, sensor_latency_s=0.02)
        inner = found[(found > 1.5) & (found < 118.5)]
        errors = match(inner, truth_between(ph, 1.5, 118.5))
        assert np.max(np.abs(errors)) < SAMPLE_PERIOD_S
        assert np.sqrt(np.mean(errors**2)) < 0.4 * SAMPLE_PERIOD_S

    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_patient_like_breathing_bias(self, seed: int) -> None:
        """Default IrregularBreathing (end-exhale jitter, sighs, pauses): every peak found,
        timed within 3 samples, rms within one (the asymmetric peaks cost ~5 ms rms)."""
        ph = Physiology(points(6.0), IrregularBreathing(seed, duration_s=200))
        trace = LaserSensor(noise_std_mm=0.1, latency_s=0.02, seed=7).sample(
            ph.skin_height, 0.0, 120.0
        )
        found = detect_peaks(trace.t_s, trace.value_m, trace.valid, sensor_latency_s=0.02)
        inner = found[(found > 1.5) & (found < 118.5)]
        errors = match(inner, truth_between(ph, 1.5, 118.5))
        assert np.max(np.abs(errors)) < 3 * SAMPLE_PERIOD_S
        assert np.sqrt(np.mean(errors**2)) < SAMPLE_PERIOD_S

    def test_latency_is_compensated_only_when_asked(self) -> None:
        ph, trace = scenario_trace("irregular_seed0_n2", latency_s=0.05)
        raw = detect_peaks(trace.t_s, trace.value_m)
        fixed = detect_peaks(trace.t_s, trace.value_m, sensor_latency_s=0.05)
        np.testing.assert_allclose(raw - fixed, 0.05)
        inner = fixed[(fixed > 1.5) & (fixed < 118.5)]
        assert np.max(np.abs(match(inner, truth_between(ph, 1.5, 118.5)))) < SAMPLE_PERIOD_S

    def test_dropout_mask_is_honoured(self) -> None:
        ph, trace = scenario_trace("irregular_seed0_n2", dropouts=[(30.0, 31.0)], latency_s=0.0)
        truth = truth_between(ph, 1.5, 118.5)
        lost = truth[(truth > 29.5) & (truth < 31.5)]
        assert lost.size == 1  # a peak falls inside the dropout
        spiked = np.where(trace.valid, trace.value_m, 1.0)  # garbage where invalid
        found = detect_peaks(trace.t_s, spiked, trace.valid)
        inner = found[(found > 1.5) & (found < 118.5)]
        kept = truth[np.abs(truth - lost[0]) > 0.1]
        assert np.max(np.abs(match(inner, kept))) < SAMPLE_PERIOD_S
        # Without the mask the garbage is taken at face value (the mask matters).
        assert detect_peaks(trace.t_s, spiked).size != inner.size

    def test_noise_only_has_no_peaks(self) -> None:
        trace = LaserSensor(noise_std_mm=0.1).sample(zero, 0.0, 60.0)
        assert detect_peaks(trace.t_s, trace.value_m).size == 0
        assert PeakDetector().process(trace.t_s, trace.value_m).size == 0

    def test_min_period_merges_close_peaks(self) -> None:
        t = np.arange(0.0, 20.0, 0.01)
        x = 1e-3 * np.sin(2 * np.pi * t / 1.0) ** 2  # peaks every 0.5 s, at 0.25 + k/2
        options = {"prominence_m": 5e-4, "cutoff_hz": 5.0, "fit_half_window_s": 0.1}
        every = detect_peaks(t, x, min_period_s=0.4, **options)
        np.testing.assert_allclose(every, 0.25 + 0.5 * np.arange(40), atol=1e-3)
        merged = detect_peaks(t, x, min_period_s=0.9, **options)
        assert 19 <= merged.size <= 21 and np.all(np.diff(merged) >= 0.9)

    @pytest.mark.parametrize(
        ("args", "kwargs"),
        [
            ((np.arange(5.0), np.zeros(4)), {}),
            ((np.arange(5.0)[::-1], np.zeros(5)), {}),
            ((np.arange(5.0), np.full(5, np.nan)), {}),
            ((np.arange(5.0), np.zeros(5), np.ones(5)), {}),
            ((np.arange(5.0), np.zeros(5)), {"min_period_s": -1.0}),
            ((np.arange(5.0), np.zeros(5)), {"prominence_m": 0.0}),
        ],
    )
    def test_bad_input_raises(self, args, kwargs) -> None:
        with pytest.raises(InvalidInputError):
            detect_peaks(*args, **kwargs)


class TestPeakDetector:
    @pytest.mark.parametrize("name", sorted(SCENARIOS))
    def test_online_peak_times_within_one_sample(self, name: str) -> None:
        ph, trace = scenario_trace(name)
        detector = PeakDetector(prominence_m=1e-3, sensor_latency_s=0.02)
        found = []
        for t, x, ok in zip(trace.t_s, trace.value_m, trace.valid, strict=True):
            peak = detector.update(t, x, ok)
            if peak is not None:
                assert peak < t - 0.5  # the estimated peak time, not the confirmation time
                found.append(peak)
        found = np.array(found)
        inner = found[(found > 1.5) & (found < 118.5)]
        errors = match(inner, truth_between(ph, 1.5, 118.5))
        assert np.max(np.abs(errors)) < SAMPLE_PERIOD_S
        # Latency ~ max(fit_half_window_s, t_fall) + smooth_s / 2 + sensor latency = 0.87 s,
        # give or take where noise puts the running maximum.
        latency = np.array([e.latency_s for e in detector.events])
        assert np.all((latency > 0.75) & (latency < 1.0))
        assert np.mean(latency) == pytest.approx(0.87, abs=0.03)
        assert detector.rejected == 0

    def test_dropout_at_a_peak_is_not_reported(self) -> None:
        ph, trace = scenario_trace("irregular_seed0_n2", dropouts=[(30.0, 31.0)], latency_s=0.0)
        truth = truth_between(ph, 1.5, 118.5)
        lost = truth[(truth > 29.5) & (truth < 31.5)]
        spiked = np.where(trace.valid, trace.value_m, 1.0)
        found = PeakDetector().process(trace.t_s, spiked, trace.valid)
        inner = found[(found > 1.5) & (found < 118.5)]
        kept = truth[np.abs(truth - lost[0]) > 0.1]
        assert np.max(np.abs(match(inner, kept))) < SAMPLE_PERIOD_S

    def test_random_dropouts_never_give_wrong_peaks(self) -> None:
        ph, trace = scenario_trace(
            "irregular_seed2_n2_10mm", 200.0, dropout_rate_hz=0.2, dropout_mean_s=0.3
        )
        found = PeakDetector(sensor_latency_s=0.02).process(trace.t_s, trace.value_m, trace.valid)
        truth = truth_between(ph, 0.0, 200.0)
        nearest = truth[np.argmin(np.abs(found[:, None] - truth[None, :]), axis=1)]
        assert np.max(np.abs(found - nearest)) < SAMPLE_PERIOD_S  # every report is right
        assert found.size >= 0.8 * truth_between(ph, 1.5, 198.5).size  # few are skipped

    def test_first_peak_needs_a_rise(self) -> None:
        ph = Physiology(points(6.0))
        t = np.arange(2.0, 10.0, 0.01)  # starts at a peak (t = 2 s)
        found = PeakDetector().process(t, ph.skin_height(t))
        np.testing.assert_allclose(found, [6.0], atol=1e-3)

    def test_reset_and_state(self) -> None:
        ph = Physiology(points(6.0))
        t = np.arange(0.0, 10.0, 0.01)
        detector = PeakDetector()
        assert detector.process(t[:500], ph.skin_height(t[:500])).size == 1  # peak at 2 s
        assert detector.state == "seeking_trough"
        assert detector.process(t[500:], ph.skin_height(t[500:])).size == 1  # peak at 6 s
        assert detector.last_event is not None and detector.state == "seeking_peak"
        detector.reset()
        assert detector.events == [] and detector.last_event is None
        assert detector.process(t, ph.skin_height(t)).size == 2

    def test_bad_updates_raise(self) -> None:
        detector = PeakDetector()
        detector.update(0.0, 0.0, True)
        with pytest.raises(InvalidInputError):
            detector.update(0.0, 0.0, True)
        with pytest.raises(InvalidInputError):
            detector.update(0.01, float("nan"), True)
        assert detector.update(0.02, float("nan"), False) is None  # ignored when invalid

    @pytest.mark.parametrize(
        "kwargs",
        [
            {"prominence_m": 0.0},
            {"prominence_m": float("nan")},
            {"fit_half_window_s": -0.1},
            {"smooth_s": -1.0},
            {"max_gap_s": 0.0},
            {"sensor_latency_s": -0.01},
        ],
    )
    def test_bad_options_raise(self, kwargs: dict) -> None:
        with pytest.raises(InvalidInputError):
            PeakDetector(**kwargs)
