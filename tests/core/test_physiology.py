"""Breathing, heartbeat and the motion of M2 and the focus (ppsr_core.physiology)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from ppsr_core.errors import InvalidInputError
from ppsr_core.physiology import (
    BreathingModel,
    HeartbeatModel,
    IrregularBreathing,
    MotionPoints,
    Physiology,
)

# The paper scenario's points (robot frame, metres).
PAPER_POINTS = MotionPoints(
    skin_marker_expiration=(0.25, 0.26, 0.30),
    skin_marker_inhalation=(0.26, 0.27, 0.185),
    focus_expiration=(0.30, 0.305, 0.20),
    focus_inhalation=(0.20, 0.20, 0.10),
)


def central_difference(f, t: np.ndarray, h: float) -> np.ndarray:
    return (np.asarray(f(t + h)) - np.asarray(f(t - h))) / (2.0 * h)


def assert_derivative(f, df, t: np.ndarray, h: float = 1e-5, rtol: float = 1e-6) -> None:
    """df matches the central difference of f to rtol relative to df's overall scale."""
    numeric = central_difference(f, t, h)
    analytic = np.asarray(df(t))
    scale = max(float(np.max(np.abs(analytic))), 1e-12)
    np.testing.assert_allclose(analytic, numeric, rtol=0, atol=rtol * scale)


# --- breathing --------------------------------------------------------------------------------


class TestBreathingModel:
    def test_defaults_follow_the_brief(self) -> None:
        b = BreathingModel()
        assert (b.period_s, b.exponent_n, b.phase_rad) == (4.0, 2, 0.0)

    @pytest.mark.parametrize("n", [1, 2, 3, 4])
    @pytest.mark.parametrize("period_s", [2.5, 4.0, 6.0])
    def test_extremes_at_end_of_expiration_and_inhalation(self, n: int, period_s: float) -> None:
        b = BreathingModel(period_s=period_s, exponent_n=n)
        k = np.arange(-3, 4)
        np.testing.assert_allclose(b.fraction(k * period_s), 0.0, atol=1e-15)
        np.testing.assert_allclose(b.fraction((k + 0.5) * period_s), 1.0, rtol=0, atol=1e-15)
        # Turning points: zero velocity there.
        np.testing.assert_allclose(b.fraction_dot(k * period_s), 0.0, atol=1e-12)
        np.testing.assert_allclose(b.fraction_dot((k + 0.5) * period_s), 0.0, atol=1e-12)
        t = np.linspace(0.0, 3 * period_s, 3001)
        s = b.fraction(t)
        assert s.min() >= 0.0 and s.max() <= 1.0
        assert s.max() == pytest.approx(1.0, abs=1e-6)

    def test_periodic(self) -> None:
        b = BreathingModel(period_s=3.7, exponent_n=3, phase_rad=0.4)
        t = np.linspace(-5.0, 5.0, 1001)
        for f in (b.fraction, b.fraction_dot, b.fraction_ddot, b.lateral, b.lateral_dot):
            np.testing.assert_allclose(f(t + 3.7), f(t), atol=1e-9)
            np.testing.assert_allclose(f(t + 5 * 3.7), f(t), atol=1e-8)

    def test_is_lujan_curve(self) -> None:
        """s = (z0 - z) / b for Lujan's z = z0 - b cos^{2n}(pi t/T - phi_L), phi_L = phi + pi/2."""
        b = BreathingModel(period_s=4.0, exponent_n=2, phase_rad=0.3)
        t = np.linspace(0, 8, 401)
        z0, amp = 0.30, 0.115
        z = z0 - amp * np.cos(math.pi * t / 4.0 - (0.3 + math.pi / 2)) ** 4
        np.testing.assert_allclose(b.fraction(t), (z0 - z) / amp, atol=1e-12)

    def test_dwells_at_end_of_expiration(self) -> None:
        """Lujan's shape: more time near expiration than near inhalation."""
        b = BreathingModel()
        s = b.fraction(np.linspace(0, 4, 40001))
        assert np.mean(s < 0.1) > 2.0 * np.mean(s > 0.9)

    def test_phase_shifts_end_of_expiration(self) -> None:
        b = BreathingModel(period_s=4.0, phase_rad=math.pi / 4)
        assert b.fraction(1.0) == pytest.approx(0.0, abs=1e-15)
        assert b.fraction(3.0) == pytest.approx(1.0)

    @given(
        period_s=st.floats(1.0, 10.0),
        n=st.integers(1, 6),
        phase=st.floats(-math.pi, math.pi),
    )
    def test_derivatives_match_finite_differences(
        self, period_s: float, n: int, phase: float
    ) -> None:
        b = BreathingModel(period_s=period_s, exponent_n=n, phase_rad=phase)
        t = np.linspace(-period_s, 2 * period_s, 97)
        assert_derivative(b.fraction, b.fraction_dot, t)
        assert_derivative(b.fraction_dot, b.fraction_ddot, t)
        assert_derivative(b.lateral, b.lateral_dot, t)
        assert_derivative(b.lateral_dot, b.lateral_ddot, t)

    def test_vectorised_shapes_and_scalars(self) -> None:
        b = BreathingModel()
        assert isinstance(b.fraction(1.0), float)
        assert b.fraction(np.zeros((2, 5))).shape == (2, 5)
        assert b.fraction([0.0, 1.0, 2.0]).shape == (3,)
        assert b.baseline(np.zeros(4)).tolist() == [0.0] * 4

    def test_event_times(self) -> None:
        b = BreathingModel(period_s=4.0)
        np.testing.assert_allclose(b.cycle_starts(0.0, 12.0), [0.0, 4.0, 8.0, 12.0])
        np.testing.assert_allclose(b.inhalation_peaks(0.0, 12.0), [2.0, 6.0, 10.0])
        np.testing.assert_allclose(b.fraction(b.inhalation_peaks(-8, 8)), 1.0)

    @pytest.mark.parametrize(
        "kwargs",
        [
            {"period_s": -4.0},
            {"period_s": 0.0},
            {"period_s": float("nan")},
            {"period_s": float("inf")},
            {"period_s": 1e6},
            {"period_s": "4"},
            {"period_s": True},
            {"exponent_n": 0},
            {"exponent_n": 2.5},
            {"exponent_n": -1},
            {"phase_rad": float("nan")},
        ],
    )
    def test_bad_parameters_raise(self, kwargs: dict) -> None:
        with pytest.raises(InvalidInputError) as info:
            BreathingModel(**kwargs)
        assert info.value.details["name"] == next(iter(kwargs))

    @pytest.mark.parametrize("t", [float("nan"), [0.0, float("inf")], "abc", [[1, 2], [3]]])
    def test_bad_times_raise(self, t) -> None:
        with pytest.raises(InvalidInputError):
            BreathingModel().fraction(t)


# --- heartbeat --------------------------------------------------------------------------------


class TestHeartbeatModel:
    def test_presets(self) -> None:
        human, pig = HeartbeatModel.human(), HeartbeatModel.pig()
        assert human.rate_bpm == 70.0 and human.period_s == pytest.approx(60 / 70)
        assert pig.rate_bpm == 96.0 and pig.period_s == pytest.approx(0.625)
        assert HeartbeatModel() == human

    def test_waveform_spans_unit_range_with_zero_mean(self) -> None:
        hb = HeartbeatModel.pig(amplitude_mm=2.0)
        t = np.linspace(0.0, hb.period_s, 20001)[:-1]
        w = hb.waveform(t)
        assert np.max(np.abs(w)) == pytest.approx(1.0, abs=1e-6)
        assert np.all(np.abs(w) <= 1.0 + 1e-12)
        assert abs(np.mean(w)) < 1e-12
        # Signal in metres: amplitude 2 mm.
        assert np.max(np.abs(hb.signal(t))) == pytest.approx(2e-3, rel=1e-6)
        # Not a plain sinusoid: asymmetric beat.
        assert w.max() - abs(w.min()) > 0.2

    def test_periodic(self) -> None:
        hb = HeartbeatModel(rate_bpm=80.0, phase_rad=0.7)
        t = np.linspace(0, 3, 301)
        np.testing.assert_allclose(hb.signal(t + hb.period_s), hb.signal(t), atol=1e-15)
        np.testing.assert_allclose(
            hb.signal_ddot(t + 7 * hb.period_s), hb.signal_ddot(t), atol=1e-9
        )

    @given(rate=st.floats(40.0, 180.0), amplitude=st.floats(0.1, 5.0))
    def test_derivatives_match_finite_differences(self, rate: float, amplitude: float) -> None:
        hb = HeartbeatModel(rate_bpm=rate, amplitude_mm=amplitude)
        t = np.linspace(0.0, 2.0, 83)
        assert_derivative(hb.signal, hb.signal_dot, t, h=1e-6)
        assert_derivative(hb.signal_dot, hb.signal_ddot, t, h=1e-6)

    def test_custom_harmonics(self) -> None:
        hb = HeartbeatModel(rate_bpm=60.0, amplitude_mm=1.0, harmonics=((1.0, 0.0),))
        np.testing.assert_allclose(hb.waveform([0.25, 0.5]), [1.0, 0.0], atol=1e-12)

    @pytest.mark.parametrize(
        "kwargs",
        [
            {"rate_bpm": 0.0},
            {"rate_bpm": -70.0},
            {"rate_bpm": float("nan")},
            {"amplitude_mm": -1.0},
            {"amplitude_mm": float("inf")},
            {"harmonics": ()},
            {"harmonics": ((0.0, 0.0),)},
            {"harmonics": ((1.0,),)},
            {"harmonics": ((-1.0, 0.0),)},
        ],
    )
    def test_bad_parameters_raise(self, kwargs: dict) -> None:
        with pytest.raises(InvalidInputError):
            HeartbeatModel(**kwargs)

    def test_bad_order_raises(self) -> None:
        with pytest.raises(InvalidInputError):
            HeartbeatModel().waveform(0.0, order=3)


# --- motion points and physiology -------------------------------------------------------------


class TestMotionPoints:
    def test_arrays_are_read_only_copies(self) -> None:
        p = np.array([0.1, 0.2, 0.3])
        pts = MotionPoints(p, p + 0.01, p + 0.1, p + 0.12)
        p[0] = 99.0
        assert pts.skin_marker_expiration[0] == 0.1
        with pytest.raises(ValueError):
            pts.focus_inhalation[0] = 1.0

    def test_transformed(self) -> None:
        c, s = math.cos(0.3), math.sin(0.3)
        T = np.array([[c, -s, 0, 0.1], [s, c, 0, -0.2], [0, 0, 1, 0.05], [0, 0, 0, 1]])
        moved = PAPER_POINTS.transformed(T)
        np.testing.assert_allclose(
            moved.focus_inhalation, T[:3, :3] @ PAPER_POINTS.focus_inhalation + T[:3, 3]
        )
        assert np.linalg.norm(moved.skin_marker_displacement) == pytest.approx(
            np.linalg.norm(PAPER_POINTS.skin_marker_displacement)
        )

    def test_to_dict(self) -> None:
        d = PAPER_POINTS.to_dict()
        assert d["skin_marker"]["inhalation"] == [0.26, 0.27, 0.185]
        assert d["focus"]["expiration"] == [0.30, 0.305, 0.20]

    @pytest.mark.parametrize(
        "bad", [(0.1, 0.2), (0.1, 0.2, float("nan")), "abc", ((1, 2, 3), (4, 5, 6))]
    )
    def test_bad_points_raise(self, bad) -> None:
        with pytest.raises(InvalidInputError):
            MotionPoints(bad, (0, 0, 0), (0, 0, 0), (0, 0, 0))


class TestPhysiology:
    def test_points_exactly_at_ct_positions(self) -> None:
        for hysteresis_mm in (0.0, 3.0):
            ph = Physiology(PAPER_POINTS, BreathingModel(period_s=4.0), hysteresis_mm=hysteresis_mm)
            t = np.array([0.0, 2.0, 4.0, 6.0])
            skin, focus = ph.skin_marker(t), ph.focus(t)
            for i, key in enumerate(["expiration", "inhalation"] * 2):
                np.testing.assert_allclose(
                    skin[i], getattr(PAPER_POINTS, f"skin_marker_{key}"), atol=1e-15
                )
                np.testing.assert_allclose(
                    focus[i], getattr(PAPER_POINTS, f"focus_{key}"), atol=1e-15
                )

    def test_moves_on_the_segment_without_hysteresis(self) -> None:
        ph = Physiology(PAPER_POINTS)
        t = np.linspace(0, 4, 101)
        s = ph.breathing.fraction(t)
        expected = PAPER_POINTS.focus_expiration + s[:, None] * PAPER_POINTS.focus_displacement
        np.testing.assert_allclose(ph.focus(t), expected, atol=1e-15)

    def test_output_shapes(self) -> None:
        ph = Physiology(PAPER_POINTS, heartbeat=HeartbeatModel.pig())
        assert ph.skin_marker(0.5).shape == (3,)
        assert ph.focus(np.zeros(7)).shape == (7, 3)
        assert ph.focus_acc(np.zeros((2, 4))).shape == (2, 4, 3)
        assert isinstance(ph.skin_height(0.5), float)
        assert ph.skin_height(np.zeros(3)).shape == (3,)

    def test_hysteresis_zero_at_turns_and_right_magnitude(self) -> None:
        h_mm = 3.0  # skin fraction 1: M2 loops like the focus
        ph = Physiology(PAPER_POINTS, hysteresis_mm=h_mm, skin_hysteresis_fraction=1.0)
        plain = Physiology(PAPER_POINTS)
        T = ph.period_s
        e_lat = ph.hysteresis_direction
        assert abs(float(e_lat @ ph.skin_marker_direction)) < 1e-12
        offset = lambda t: (ph.skin_marker(t) - plain.skin_marker(t)) @ e_lat  # noqa: E731
        # Zero (with zero slope) at end of expiration and end of inhalation.
        np.testing.assert_allclose(offset(np.array([0.0, T / 2, T])), 0.0, atol=1e-15)
        np.testing.assert_allclose(ph.skin_marker_vel(0.0), plain.skin_marker_vel(0.0), atol=1e-15)
        # +H/2 mid-inhalation, -H/2 mid-expiration: the two paths are H apart at the same s.
        assert offset(T / 4) == pytest.approx(h_mm * 0.5e-3, rel=1e-12)
        assert offset(3 * T / 4) == pytest.approx(-h_mm * 0.5e-3, rel=1e-12)
        assert ph.breathing.fraction(T / 4) == pytest.approx(ph.breathing.fraction(3 * T / 4))
        gap = np.linalg.norm(ph.skin_marker(T / 4) - ph.skin_marker(3 * T / 4))
        assert gap == pytest.approx(h_mm * 1e-3, rel=1e-9)
        # Never more than H/2 off the straight path, and the offset is purely lateral.
        t = np.linspace(0, 2 * T, 2001)
        dev = ph.skin_marker(t) - plain.skin_marker(t)
        assert np.max(np.abs(dev @ e_lat)) <= h_mm * 0.5e-3 * (1 + 1e-12)
        np.testing.assert_allclose(dev @ ph.skin_marker_direction, 0.0, atol=1e-15)
        np.testing.assert_allclose(ph.skin_height(t), plain.skin_height(t), atol=1e-15)

    def test_focus_loops_while_the_skin_does_not(self) -> None:
        """Skin fraction 0 (default): at mid-breath (same s on the way in and out) the focus's
        inhale and exhale positions are hysteresis_mm apart, M2's coincide."""
        h_mm = 3.0
        ph = Physiology(PAPER_POINTS, hysteresis_mm=h_mm)
        T = ph.period_s
        assert ph.breathing.fraction(T / 4) == pytest.approx(ph.breathing.fraction(3 * T / 4))
        focus_gap = np.linalg.norm(ph.focus(T / 4) - ph.focus(3 * T / 4))
        skin_gap = np.linalg.norm(ph.skin_marker(T / 4) - ph.skin_marker(3 * T / 4))
        assert focus_gap == pytest.approx(h_mm * 1e-3, rel=1e-9)
        assert skin_gap < 1e-12
        half = Physiology(PAPER_POINTS, hysteresis_mm=h_mm, skin_hysteresis_fraction=0.5)
        skin_gap = np.linalg.norm(half.skin_marker(T / 4) - half.skin_marker(3 * T / 4))
        assert skin_gap == pytest.approx(0.5 * h_mm * 1e-3, rel=1e-9)
        # The laser sees no lateral term either way.
        t = np.linspace(0, 2 * T, 401)
        np.testing.assert_allclose(ph.skin_height(t), Physiology(PAPER_POINTS).skin_height(t))

    def test_drift_moves_each_point_along_its_own_displacement(self) -> None:
        quiet = dict(period_cv=0.0, amplitude_cv=0.0, end_exhale_sd=0.0)
        drifting = Physiology(PAPER_POINTS, IrregularBreathing(0, drift_mm_per_min=1.2, **quiet))
        still = Physiology(PAPER_POINTS, IrregularBreathing(0, drift_mm_per_min=0.0, **quiet))
        travel = np.linalg.norm(PAPER_POINTS.skin_marker_displacement)
        t = np.array([0.0, 30.0, 60.0, 150.0])
        shift = 1.2e-3 * t / 60.0  # [m] of skin
        np.testing.assert_allclose(
            drifting.focus(t) - still.focus(t),
            (shift / travel)[:, None] * PAPER_POINTS.focus_displacement,
            atol=1e-15,
        )
        np.testing.assert_allclose(
            drifting.skin_marker(t) - still.skin_marker(t),
            shift[:, None] * drifting.skin_marker_direction,
            atol=1e-15,
        )
        np.testing.assert_allclose(drifting.skin_height(t) - still.skin_height(t), shift)
        # An explicit direction is a rigid translation of both points.
        rigid = dataclasses.replace(drifting, drift_direction=(1.0, 0.0, 0.0))
        for a, b in ((rigid.focus, still.focus), (rigid.skin_marker, still.skin_marker)):
            np.testing.assert_allclose(a(t) - b(t), shift[:, None] * [1.0, 0.0, 0.0], atol=1e-15)
        sample = np.linspace(0.0, 60.0, 301)
        assert_derivative(drifting.focus, drifting.focus_vel, sample, h=1e-6)

    def test_hysteresis_direction_is_projected(self) -> None:
        ph = Physiology(PAPER_POINTS, hysteresis_mm=2.0, hysteresis_direction=(1.0, 0.0, 0.0))
        assert abs(float(ph.hysteresis_direction @ ph.skin_marker_direction)) < 1e-12
        assert ph.hysteresis_direction[0] > 0.9
        with pytest.raises(InvalidInputError):
            Physiology(
                PAPER_POINTS,
                hysteresis_mm=2.0,
                hysteresis_direction=PAPER_POINTS.skin_marker_displacement,
            )

    def test_heartbeat_amplitudes_per_point(self) -> None:
        hb = HeartbeatModel.human(amplitude_mm=1.0)
        ph = Physiology(PAPER_POINTS, heartbeat=hb, skin_heartbeat_fraction=0.2)
        plain = Physiology(PAPER_POINTS)
        t = np.linspace(0, 4, 4001)
        focus_dev = ph.focus(t) - plain.focus(t)
        skin_dev = ph.skin_marker(t) - plain.skin_marker(t)
        assert np.max(np.linalg.norm(focus_dev, axis=1)) == pytest.approx(1e-3, rel=1e-4)
        assert np.max(np.linalg.norm(skin_dev, axis=1)) == pytest.approx(0.2e-3, rel=1e-4)
        np.testing.assert_allclose(np.cross(focus_dev, [0.0, 0.0, 1.0]), 0.0, atol=1e-18)

    def test_skin_height_is_laser_view(self) -> None:
        ph = Physiology(PAPER_POINTS)
        travel = np.linalg.norm(PAPER_POINTS.skin_marker_displacement)
        assert ph.skin_height(0.0) == pytest.approx(0.0, abs=1e-15)
        assert ph.skin_height(2.0) == pytest.approx(travel)
        t = np.linspace(0, 8, 801)
        assert int(np.argmax(ph.skin_height(t))) in (200, 600)
        np.testing.assert_allclose(
            ph.skin_height(t),
            (ph.skin_marker(t) - PAPER_POINTS.skin_marker_expiration) @ ph.skin_marker_direction,
            atol=1e-15,
        )

    @given(
        period_s=st.floats(2.0, 8.0),
        n=st.integers(1, 5),
        hysteresis_mm=st.floats(0.0, 5.0),
        rate=st.floats(50.0, 120.0),
    )
    def test_analytic_velocity_and_acceleration(
        self, period_s: float, n: int, hysteresis_mm: float, rate: float
    ) -> None:
        ph = Physiology(
            PAPER_POINTS,
            BreathingModel(period_s=period_s, exponent_n=n),
            heartbeat=HeartbeatModel(rate_bpm=rate, amplitude_mm=1.0),
            heartbeat_direction=(0.2, -0.3, 1.0),
            hysteresis_mm=hysteresis_mm,
        )
        t = np.linspace(0, period_s, 61)
        assert_derivative(ph.skin_marker, ph.skin_marker_vel, t)
        assert_derivative(ph.skin_marker_vel, ph.skin_marker_acc, t)
        assert_derivative(ph.focus, ph.focus_vel, t)
        assert_derivative(ph.focus_vel, ph.focus_acc, t)
        assert_derivative(ph.skin_height, ph.skin_height_dot, t)
        assert_derivative(ph.skin_height_dot, ph.skin_height_ddot, t)

    @pytest.mark.parametrize(
        "kwargs",
        [
            {"hysteresis_mm": -1.0},
            {"hysteresis_mm": float("nan")},
            {"skin_heartbeat_fraction": 1.5},
            {"heartbeat_direction": (0.0, 0.0, 0.0)},
            {"drift_direction": (1.0, float("inf"), 0.0)},
            {"skin_hysteresis_fraction": 1.5},
            {"skin_hysteresis_fraction": -0.1},
            {"breathing": "regular"},
            {"heartbeat": 70.0},
        ],
    )
    def test_bad_parameters_raise(self, kwargs: dict) -> None:
        with pytest.raises(InvalidInputError):
            Physiology(PAPER_POINTS, **kwargs)

    def test_static_skin_marker_raises(self) -> None:
        p = (0.2, 0.2, 0.2)
        with pytest.raises(InvalidInputError):
            Physiology(MotionPoints(p, p, (0.3, 0.3, 0.2), (0.3, 0.3, 0.1)))

    def test_no_nan_over_long_times(self) -> None:
        ph = Physiology(PAPER_POINTS, heartbeat=HeartbeatModel.pig(), hysteresis_mm=4.0)
        t = np.linspace(-1e4, 1e4, 100001)
        for f in (ph.skin_marker, ph.skin_marker_acc, ph.focus, ph.focus_vel, ph.skin_height):
            assert np.all(np.isfinite(f(t)))


# --- irregular breathing ----------------------------------------------------------------------


class TestIrregularBreathing:
    def test_same_seed_same_trace_different_seed_different_trace(self) -> None:
        t = np.linspace(-3.0, 130.0, 5001)
        a = IrregularBreathing(seed=7, duration_s=120.0)
        b = IrregularBreathing(seed=7, duration_s=120.0)
        c = IrregularBreathing(seed=8, duration_s=120.0)
        np.testing.assert_array_equal(a.fraction(t), b.fraction(t))
        np.testing.assert_array_equal(a.cycle_starts_s, b.cycle_starts_s)
        assert np.max(np.abs(a.fraction(t) - c.fraction(t))) > 0.1
        assert not np.allclose(a.cycle_periods_s[:10], c.cycle_periods_s[:10])

    def test_longer_duration_extends_the_same_trace(self) -> None:
        short = IrregularBreathing(seed=3, duration_s=60.0)
        long = IrregularBreathing(seed=3, duration_s=600.0)
        k = short.cycle_starts_s.size
        np.testing.assert_array_equal(long.cycle_periods_s[:k], short.cycle_periods_s)
        t = np.linspace(0.0, 60.0, 3001)
        np.testing.assert_array_equal(long.fraction(t), short.fraction(t))

    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_cycle_statistics(self, seed: int) -> None:
        ib = IrregularBreathing(
            seed=seed, period_s=4.0, duration_s=4000.0, sigh_rate_per_min=0.0, pause_probability=0.0
        )
        periods, depths = ib.cycle_periods_s, ib.cycle_amplitudes
        assert periods.size > 900
        assert np.mean(periods) == pytest.approx(4.0, rel=0.03)
        assert np.std(periods) / np.mean(periods) == pytest.approx(0.11, abs=0.012)
        assert np.mean(depths) == pytest.approx(1.0, abs=0.03)
        assert np.std(depths) / np.mean(depths) == pytest.approx(0.13, abs=0.015)
        np.testing.assert_array_equal(ib.cycle_breaths_s, periods)  # no pauses
        # Ground truth: cycles tile time from 0, peaks mid-breath, covering the duration.
        np.testing.assert_allclose(np.diff(ib.cycle_starts_s), periods[:-1], rtol=1e-12)
        np.testing.assert_allclose(ib.inhalation_peaks_s, ib.cycle_starts_s + periods / 2)
        assert ib.cycle_starts_s[0] == 0.0 and ib.end_s >= 4000.0

    def test_period_is_clipped(self) -> None:
        ib = IrregularBreathing(
            seed=5,
            period_cv=1.0,
            amplitude_cv=1.0,
            duration_s=2000.0,
            sigh_rate_per_min=0.0,
            pause_probability=0.0,
        )
        assert ib.cycle_periods_s.min() >= 0.4 * 4.0 - 1e-12
        assert ib.cycle_periods_s.max() <= 2.5 * 4.0 + 1e-12
        assert np.any(np.isclose(ib.cycle_periods_s, 1.6))  # the clip is active at cv 1
        assert ib.cycle_amplitudes.min() >= 0.2

    def test_zero_variation_is_regular_breathing(self) -> None:
        ib = IrregularBreathing(
            seed=1,
            period_cv=0.0,
            amplitude_cv=0.0,
            drift_mm_per_min=0.0,
            end_exhale_sd=0.0,
            sigh_rate_per_min=0.0,
            pause_probability=0.0,
        )
        reg = BreathingModel(period_s=4.0)
        t = np.linspace(-10.0, 700.0, 7001)
        np.testing.assert_allclose(ib.fraction(t), reg.fraction(t), atol=1e-9)
        np.testing.assert_allclose(ib.fraction_ddot(t), reg.fraction_ddot(t), atol=1e-7)

    def test_ground_truth_extremes(self) -> None:
        ib = IrregularBreathing(seed=11, duration_s=400.0, sigh_rate_per_min=2.0)
        levels = ib.end_exhale_levels
        assert levels.size == ib.cycle_starts_s.size + 1 and levels[0] == 0.0
        np.testing.assert_allclose(ib.fraction(ib.cycle_starts_s), levels[:-1], atol=1e-12)
        np.testing.assert_allclose(
            ib.fraction(ib.inhalation_peaks_s), levels[:-1] + ib.cycle_amplitudes
        )
        np.testing.assert_allclose(ib.fraction_dot(ib.inhalation_peaks_s), 0.0, atol=1e-12)
        # Each inhalation peak is the maximum of its cycle, each cycle ends at the next level.
        for k, (t0, period) in enumerate(zip(ib.cycle_starts_s, ib.cycle_periods_s, strict=True)):
            t = np.linspace(t0, t0 + period, 201, endpoint=False)
            assert ib.fraction(t).max() <= levels[k] + ib.cycle_amplitudes[k] + 1e-12
            assert ib.fraction(t).min() >= min(levels[k], levels[k + 1]) - 1e-12
        assert np.any(ib.cycle_amplitudes > 1.5) and np.any(ib.cycle_sighs)  # sighs: s > 1

    def test_end_exhale_more_stable_than_end_inhale(self) -> None:
        """Over ~200 cycles a seed: the SD of s at the ends of expiration is well below the SD
        at the ends of inhalation (research: ~2.7x)."""
        ratios = []
        for seed in range(5):
            ib = IrregularBreathing(seed=seed, duration_s=800.0, sigh_rate_per_min=0.0)
            ratio = np.std(ib.fraction(ib.inhalation_peaks_s)) / np.std(
                ib.fraction(ib.cycle_starts_s)
            )
            assert ratio >= 2.0, ratio
            assert np.std(ib.fraction(ib.cycle_starts_s)) == pytest.approx(0.05, rel=0.2)
            ratios.append(ratio)
        assert np.median(ratios) == pytest.approx(2.7, abs=0.5)

    @pytest.mark.parametrize("rate", [0.5, 1.5, -1.0])
    def test_end_exhale_drift_rate_by_linear_fit(self, rate: float) -> None:
        slopes = []
        for seed in range(3):
            ib = IrregularBreathing(seed=seed, duration_s=600.0, drift_mm_per_min=rate)
            ph = Physiology(PAPER_POINTS, ib)
            t = ib.cycle_starts_s
            slopes.append(np.polyfit(t / 60.0, ph.skin_height(t) * 1e3, 1)[0])  # [mm/min]
        assert np.mean(slopes) == pytest.approx(rate, abs=0.15)

    def test_sighs_and_pauses_at_their_rates(self) -> None:
        sighs = minutes = pauses = cycles = 0.0
        for seed in range(4):
            ib = IrregularBreathing(seed=seed, duration_s=3000.0)
            sighs += ib.cycle_sighs.sum()
            minutes += ib.end_s / 60.0
            pauses += np.count_nonzero(ib.cycle_pauses_s)
            cycles += ib.cycle_starts_s.size
            # a sigh is deeper and longer; a pause lasts 0.5-1.5 pause_s
            assert np.median(ib.cycle_amplitudes[ib.cycle_sighs]) > 1.6
            assert np.median(ib.cycle_breaths_s[ib.cycle_sighs]) > 5.0
            paused = ib.cycle_pauses_s[ib.cycle_pauses_s > 0]
            assert paused.min() >= 0.5 and paused.max() <= 1.5
        assert sighs / minutes == pytest.approx(0.5, rel=0.2)
        assert pauses / cycles == pytest.approx(0.1, abs=0.02)

    def test_pause_holds_the_end_exhale_level(self) -> None:
        ib = IrregularBreathing(seed=3, duration_s=300.0, pause_probability=0.5)
        k = np.flatnonzero(ib.cycle_pauses_s > 0)
        assert k.size > 10
        for i in k[:10]:
            t0 = ib.cycle_starts_s[i] + ib.cycle_breaths_s[i]
            t = np.linspace(t0, t0 + ib.cycle_pauses_s[i], 50, endpoint=False)
            np.testing.assert_allclose(ib.fraction(t), ib.end_exhale_levels[i + 1], atol=1e-12)
            np.testing.assert_allclose(ib.fraction_dot(t), 0.0, atol=1e-12)
            np.testing.assert_allclose(ib.lateral(t), 0.0, atol=1e-12)

    def test_continuous_and_differentiable_at_cycle_joins(self) -> None:
        ib = IrregularBreathing(
            seed=2, exponent_n=2, duration_s=100.0, pause_probability=0.5, sigh_rate_per_min=2.0
        )
        assert np.any(np.abs(np.diff(ib.end_exhale_levels)) > 0.05)  # the levels do change
        # cycle joins, peaks (where the exhale blend starts) and pause starts
        breath_ends = ib.cycle_starts_s + ib.cycle_breaths_s
        joins = np.concatenate((ib.cycle_starts_s[1:], ib.inhalation_peaks_s, breath_ends))
        eps = 1e-9
        for f in (ib.fraction, ib.fraction_dot, ib.fraction_ddot, ib.lateral, ib.lateral_dot):
            np.testing.assert_allclose(f(joins - eps), f(joins + eps), atol=1e-6)
        t = np.linspace(-5.0, 110.0, 4001)
        assert_derivative(ib.fraction, ib.fraction_dot, t, h=1e-6)
        assert_derivative(ib.fraction_dot, ib.fraction_ddot, t, h=1e-6)
        assert_derivative(ib.lateral, ib.lateral_dot, t, h=1e-6)
        assert_derivative(ib.baseline, ib.baseline_dot, t)

    def test_nominal_cycles_outside_the_random_span(self) -> None:
        ib = IrregularBreathing(seed=4, duration_s=50.0)
        assert ib.fraction(-2.0) == pytest.approx(1.0)  # nominal peak at -T/2
        last = ib.end_exhale_levels[-1]  # nominal cycles continue from the last level
        assert ib.fraction(ib.end_s + 2.0) == pytest.approx(last + 1.0)
        assert ib.fraction(ib.end_s + 4.0) == pytest.approx(last)
        np.testing.assert_allclose(ib.cycle_starts(-8.0, 0.0), [-8.0, -4.0, 0.0])
        peaks = ib.inhalation_peaks(-10.0, ib.end_s + 10.0)
        np.testing.assert_allclose(ib.fraction(peaks)[[0, 1]], 1.0)
        assert ib.fraction(peaks[-1]) == pytest.approx(1.0 + ib.end_exhale_levels[-1])
        assert np.all(np.diff(peaks) > 0)

    def test_baseline_drift(self) -> None:
        ib = IrregularBreathing(seed=0, drift_mm_per_min=1.2)
        assert ib.baseline(60.0) == pytest.approx(1.2e-3)
        assert ib.baseline_dot(10.0) == pytest.approx(1.2e-3 / 60)
        ph = Physiology(PAPER_POINTS, ib)
        s = ib.fraction(30.0)
        travel = np.linalg.norm(PAPER_POINTS.skin_marker_displacement)
        assert ph.skin_height(30.0) == pytest.approx(s * travel + 0.6e-3)
        np.testing.assert_allclose(
            ph.skin_marker(0.0) - PAPER_POINTS.skin_marker_expiration, 0.0, atol=1e-15
        )

    def test_physiology_with_irregular_breathing(self) -> None:
        ib = IrregularBreathing(seed=9, duration_s=60.0)
        ph = Physiology(PAPER_POINTS, ib, heartbeat=HeartbeatModel.human(), hysteresis_mm=3.0)
        t = np.linspace(0.0, 60.0, 601)
        assert_derivative(ph.focus, ph.focus_vel, t, h=1e-6)
        assert_derivative(ph.focus_vel, ph.focus_acc, t, h=1e-6)
        assert_derivative(ph.skin_height, ph.skin_height_dot, t, h=1e-6)
        assert np.all(np.isfinite(ph.skin_marker_acc(t)))

    def test_vectorised(self) -> None:
        ib = IrregularBreathing(seed=0)
        t = np.random.default_rng(0).uniform(-20, 700, size=(3, 50))
        assert ib.fraction(t).shape == (3, 50)
        flat = np.array([ib.fraction(float(x)) for x in t.ravel()])
        np.testing.assert_allclose(ib.fraction(t).ravel(), flat, rtol=0, atol=1e-14)

    @pytest.mark.parametrize(
        "kwargs",
        [
            {"seed": -1},
            {"seed": 1.5},
            {"period_s": -4.0},
            {"period_cv": -0.1},
            {"amplitude_cv": -0.2},
            {"period_cv": float("nan")},
            {"amplitude_cv": 2.0},
            {"drift_mm_per_min": float("inf")},
            {"duration_s": 0.0},
            {"duration_s": -5.0},
            {"exponent_n": 0},
            {"end_exhale_sd": -0.01},
            {"end_exhale_sd": 0.5},
            {"sigh_rate_per_min": -1.0},
            {"sigh_rate_per_min": float("nan")},
            {"sigh_depth": 0.5},
            {"pause_probability": 1.5},
            {"pause_s": -1.0},
            {"pause_s": "1"},
        ],
    )
    def test_bad_parameters_raise(self, kwargs: dict) -> None:
        args = {"seed": 0, **kwargs}
        with pytest.raises(InvalidInputError) as exc:
            IrregularBreathing(**args)
        (name,) = kwargs
        assert exc.value.details["name"] == name and name in str(exc.value)
