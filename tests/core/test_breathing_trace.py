"""Recorded breathing traces: validation, level finding, replay (ppsr_core.physiology.trace)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from ppsr_core.errors import BreathingTraceError, InvalidInputError
from ppsr_core.physiology import (
    BreathingTrace,
    IrregularBreathing,
    MotionPoints,
    Physiology,
    RecordedBreathing,
    make_example_trace,
    trace_to_csv,
)
from ppsr_core.physiology import trace as trace_mod

ASSETS = Path(__file__).resolve().parents[2] / "ui_assets" / "traces"
PERIOD_S = 4.0
EXHALE_MM, INHALE_MM = 2.0, 12.0


def synthetic(
    duration_s: float = 120.0, rate_hz: float = 25.0, noise_mm: float = 0.05, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Regular Lujan breathing (n = 2) from 2 mm (end-exhale) to 12 mm (end-inhale)."""
    t = np.arange(int(duration_s * rate_hz) + 1) / rate_hz
    s = np.sin(math.pi * t / PERIOD_S) ** 4
    noise = np.random.default_rng(seed).normal(0.0, noise_mm, t.size)
    return t, EXHALE_MM + (INHALE_MM - EXHALE_MM) * s + noise


def write(tmp_path: Path, text: str | bytes, name: str = "trace.csv") -> Path:
    path = tmp_path / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text, encoding="utf-8")
    return path


def csv_text(t: np.ndarray, d: np.ndarray, header: str = "t_s,displacement_mm") -> str:
    return (
        header + "\n" + "".join(f"{float(a)!r},{float(b)!r}\n" for a, b in zip(t, d, strict=True))
    )


@pytest.fixture(scope="module")
def good() -> BreathingTrace:
    return BreathingTrace.from_arrays(*synthetic())


# --- levels ------------------------------------------------------------------------------------


class TestLevels:
    def test_levels_period_and_peaks_of_a_known_trace(self, good: BreathingTrace) -> None:
        assert good.end_exhale_level_mm == pytest.approx(EXHALE_MM, abs=0.1)
        assert good.end_inhale_level_mm == pytest.approx(INHALE_MM, abs=0.1)
        assert good.period_s == pytest.approx(PERIOD_S, abs=0.02)
        truth = PERIOD_S * (np.arange(30) + 0.5)
        assert good.breath_count == truth.size
        np.testing.assert_allclose(good.peak_times_s, truth, atol=0.02)
        inner = PERIOD_S * np.arange(1, 30)
        np.testing.assert_allclose(good.trough_times_s, inner, atol=0.4)  # flat troughs

    def test_arrays_are_read_only_copies(self) -> None:
        t, d = synthetic()
        tr = BreathingTrace.from_arrays(t, d)
        d[:] = 0.0
        assert tr.displacement_mm.max() > 10.0
        for arr in (tr.t_s, tr.displacement_mm, tr.peak_times_s, tr.trough_times_s):
            with pytest.raises(ValueError):
                arr[0] = 1.0


# --- CSV ---------------------------------------------------------------------------------------


class TestCsv:
    def test_round_trip(self, tmp_path: Path, good: BreathingTrace) -> None:
        path = tmp_path / "out.csv"
        trace_to_csv(good, path)
        assert path.read_text(encoding="utf-8").splitlines()[0] == "t_s,displacement_mm"
        back = BreathingTrace.from_csv(path)
        np.testing.assert_array_equal(back.t_s, good.t_s)
        np.testing.assert_array_equal(back.displacement_mm, good.displacement_mm)
        assert back.end_inhale_level_mm == good.end_inhale_level_mm

    def test_whitespace_blank_lines_and_bom_tolerated(self, tmp_path: Path) -> None:
        t, d = synthetic()
        body = "".join(f" {float(a)!r} ,\t{float(b)!r} \n" for a, b in zip(t, d, strict=True))
        path = write(tmp_path, ("\ufeff t_s , displacement_mm \n\n" + body + "\n\n").encode())
        tr = BreathingTrace.from_csv(path)
        assert tr.t_s.size == t.size

    @pytest.mark.parametrize("name", ["calm.csv", "irregular.csv"])
    def test_shipped_traces(self, name: str) -> None:
        tr = BreathingTrace.from_csv(ASSETS / name)
        assert tr.duration_s >= 120.0 and tr.breath_count >= 25
        assert 1.0 / np.median(np.diff(tr.t_s)) == pytest.approx(25.0)
        rb = RecordedBreathing(tr)
        t = np.linspace(0.0, 600.0, 60001)
        assert np.all(np.isfinite(rb.fraction(t)))
        if name == "irregular.csv":
            assert rb.fraction(t).max() > 1.4  # its sigh

    def test_example_is_deterministic(self) -> None:
        a = make_example_trace(3, "irregular", duration_s=60.0)
        b = make_example_trace(3, "irregular", duration_s=60.0)
        np.testing.assert_array_equal(a.displacement_mm, b.displacement_mm)
        with pytest.raises(BreathingTraceError, match="kind"):
            make_example_trace(3, "panting")

    def test_command_line_writes_a_trace(self, tmp_path: Path, capsys) -> None:
        out = tmp_path / "ex.csv"
        assert trace_mod.main(["--make-example", str(out), "--seed", "4"]) == 0
        assert BreathingTrace.from_csv(out).duration_s == pytest.approx(150.0)
        assert "breaths" in capsys.readouterr().out


# --- refusals ----------------------------------------------------------------------------------


def refused(call, field: str, *words: str) -> BreathingTraceError:
    with pytest.raises(BreathingTraceError) as exc:
        call()
    err = exc.value
    assert isinstance(err, InvalidInputError)
    assert err.field == field == err.details["field"], err
    for word in words:
        assert word in str(err), (word, str(err))
    return err


class TestCsvRefusals:
    def test_not_a_file(self, tmp_path: Path) -> None:
        refused(lambda: BreathingTrace.from_csv(tmp_path / "missing.csv"), "path", "not a file")
        refused(lambda: BreathingTrace.from_csv(tmp_path), "path", "not a file")

    def test_unreadable(self, tmp_path: Path, monkeypatch) -> None:
        path = write(tmp_path, csv_text(*synthetic()))

        def deny(self):
            raise PermissionError(13, "Permission denied")

        monkeypatch.setattr(Path, "read_bytes", deny)
        refused(lambda: BreathingTrace.from_csv(path), "path", "cannot read", "Permission denied")

    def test_not_utf8(self, tmp_path: Path) -> None:
        path = write(tmp_path, b"t_s,displacement_mm\n0.0,1.0\n0.04,\xff\xfe\n")
        err = refused(lambda: BreathingTrace.from_csv(path), "encoding", "UTF-8", "line 3")
        assert err.details["line"] == 3

    def test_too_large_file(self, tmp_path: Path, monkeypatch) -> None:
        path = write(tmp_path, csv_text(*synthetic()))
        monkeypatch.setattr(trace_mod, "MAX_FILE_BYTES", 1000)
        refused(lambda: BreathingTrace.from_csv(path), "path", "too large", "1000 bytes")

    def test_too_many_rows(self, tmp_path: Path, monkeypatch) -> None:
        path = write(tmp_path, csv_text(*synthetic()))
        monkeypatch.setattr(trace_mod, "MAX_SAMPLES", 100)
        refused(lambda: BreathingTrace.from_csv(path), "samples", "too many samples", "100")

    @pytest.mark.parametrize("header", ["time,displacement_mm", "t_s;displacement_mm", "t_s"])
    def test_wrong_header(self, tmp_path: Path, header: str) -> None:
        path = write(tmp_path, csv_text(*synthetic(), header=header))
        err = refused(
            lambda: BreathingTrace.from_csv(path), "header", "found", "t_s,displacement_mm"
        )
        assert err.details["line"] == 1

    def test_empty_file(self, tmp_path: Path) -> None:
        refused(lambda: BreathingTrace.from_csv(write(tmp_path, "")), "header", "empty")

    def test_non_numeric_cell(self, tmp_path: Path) -> None:
        lines = csv_text(*synthetic()).splitlines()
        lines[10] = "0.36,abc"
        path = write(tmp_path, "\n".join(lines))
        err = refused(
            lambda: BreathingTrace.from_csv(path), "displacement_mm", "non-numeric", "line 11"
        )
        assert err.details["line"] == 11

    def test_wrong_cell_count(self, tmp_path: Path) -> None:
        lines = csv_text(*synthetic()).splitlines()
        lines[5] = "0.16,1.0,2.0"
        refused(
            lambda: BreathingTrace.from_csv(write(tmp_path, "\n".join(lines))),
            "samples",
            "line 6",
            "3 cells",
        )

    @pytest.mark.parametrize("cell", ["nan", "inf", "-inf"])
    def test_not_finite_names_the_line(self, tmp_path: Path, cell: str) -> None:
        lines = csv_text(*synthetic()).splitlines()
        lines[20] = f"0.76,{cell}"
        path = write(tmp_path, "\n".join(lines))
        refused(lambda: BreathingTrace.from_csv(path), "displacement_mm", "not finite", "line 21")

    def test_time_not_increasing_names_the_line(self, tmp_path: Path) -> None:
        t, d = synthetic()
        t[30] = t[29]
        err = refused(
            lambda: BreathingTrace.from_csv(write(tmp_path, csv_text(t, d))),
            "t_s",
            "strictly increasing",
            "line 32",
        )
        assert err.details["index"] == 30


class TestArrayRefusals:
    def test_shapes_and_types(self) -> None:
        refused(lambda: BreathingTrace.from_arrays([0.0, 1.0], [0.0]), "samples", "same length")
        refused(lambda: BreathingTrace.from_arrays(np.zeros((3, 2)), np.zeros(3)), "t_s", "1-D")
        refused(lambda: BreathingTrace.from_arrays(["a", "b"], [1, 2]), "t_s", "numeric")

    def test_not_increasing(self) -> None:
        t, d = synthetic()
        t[100] = t[98]
        refused(lambda: BreathingTrace.from_arrays(t, d), "t_s", "strictly increasing", "100")

    def test_nan(self) -> None:
        t, d = synthetic()
        d[7] = np.nan
        refused(lambda: BreathingTrace.from_arrays(t, d), "displacement_mm", "sample 7")

    def test_too_short(self) -> None:
        refused(
            lambda: BreathingTrace.from_arrays(*synthetic(duration_s=20.0)),
            "t_s",
            "too short",
            "30 s",
        )

    def test_sampling_rate_too_low(self) -> None:
        refused(
            lambda: BreathingTrace.from_arrays(*synthetic(rate_hz=4.0)),
            "t_s",
            "sampling rate too low",
            "5 Hz",
        )

    def test_gap(self) -> None:
        t, d = synthetic()
        keep = (t < 50.0) | (t > 51.5)
        err = refused(lambda: BreathingTrace.from_arrays(t[keep], d[keep]), "t_s", "gap", "> 1 s")
        assert err.details["gap_s"] == pytest.approx(1.56, abs=0.01)

    def test_too_many_samples(self) -> None:
        n = trace_mod.MAX_SAMPLES + 1
        t = np.arange(n) / 1000.0
        refused(lambda: BreathingTrace.from_arrays(t, np.zeros(n)), "samples", "too many", "200000")

    def test_flat_line(self) -> None:
        t, _ = synthetic()
        d = 5.0 + 0.1 * np.sin(t)
        refused(lambda: BreathingTrace.from_arrays(t, d), "displacement_mm", "flat line", "0.5 mm")

    def test_absurd_values(self) -> None:
        t, d = synthetic()
        refused(
            lambda: BreathingTrace.from_arrays(t, d + 250.0),
            "displacement_mm",
            "beyond +-200 mm",
        )
        refused(
            lambda: BreathingTrace.from_arrays(t, d * 12.0),
            "displacement_mm",
            "range",
            "> 100 mm",
        )

    def test_too_few_breaths(self) -> None:
        t = np.arange(0.0, 60.0, 0.04)
        d = 5.0 * np.sin(math.pi * t / 20.0) ** 4  # 3 breaths of 20 s
        refused(lambda: BreathingTrace.from_arrays(t, d), "breaths", "too few breaths", "5")
        ramp = np.linspace(0.0, 5.0, t.size)  # a drift, no breathing
        refused(lambda: BreathingTrace.from_arrays(t, ramp), "breaths", "too few breaths")


# --- replay ------------------------------------------------------------------------------------


def central(f, t: np.ndarray, h: float = 1e-5) -> np.ndarray:
    return (np.asarray(f(t + h)) - np.asarray(f(t - h))) / (2.0 * h)


class TestRecordedBreathing:
    def test_fraction_is_zero_and_one_at_the_median_levels(self, good: BreathingTrace) -> None:
        rb = RecordedBreathing(good)
        assert np.median(rb.fraction(rb.cycle_starts(0.0, 120.0))) == pytest.approx(0.0, abs=1e-3)
        assert np.median(rb.fraction(rb.inhalation_peaks_s)) == pytest.approx(1.0, abs=1e-3)
        # s is the normalised displacement between the levels.
        t = np.linspace(rb.loop_start_s, rb.loop_end_s, 500)
        d_expected = EXHALE_MM + (INHALE_MM - EXHALE_MM) * np.sin(math.pi * t / PERIOD_S) ** 4
        span = good.end_inhale_level_mm - good.end_exhale_level_mm
        s_expected = (d_expected - good.end_exhale_level_mm) / span
        np.testing.assert_allclose(rb.fraction(t), s_expected, atol=0.03)
        assert rb.period_s == good.period_s
        assert rb.baseline(3.0) == 0.0 and rb.baseline_dot(3.0) == 0.0

    def test_peaks_match_the_synthetic_truth(self, good: BreathingTrace) -> None:
        rb = RecordedBreathing(good)
        truth = PERIOD_S * (np.arange(30) + 0.5)
        inner = truth[(truth > rb.loop_start_s) & (truth < rb.loop_end_s)]
        np.testing.assert_allclose(rb.inhalation_peaks_s, inner, atol=0.02)
        np.testing.assert_allclose(rb.inhalation_peaks(9.0, 51.0), truth[2:13], atol=0.02)

    def test_peaks_of_irregular_breathing_match_its_ground_truth(self) -> None:
        ib = IrregularBreathing(5, duration_s=200.0, end_exhale_sd=0.0)
        t = np.arange(0.0, 180.0, 0.02)
        d = 12.0 * ib.fraction(t) + np.random.default_rng(1).normal(0.0, 0.1, t.size)
        rb = RecordedBreathing(BreathingTrace.from_arrays(t, d))
        truth = ib.inhalation_peaks(rb.loop_start_s, rb.loop_end_s)
        assert rb.inhalation_peaks_s.size == truth.size
        np.testing.assert_allclose(rb.inhalation_peaks_s, truth, atol=0.03)

    def test_deep_breath_extrapolates_beyond_one(self) -> None:
        t, d = synthetic()
        deep = (t > 40.0) & (t < 44.0)  # the breath peaking at 42 s, twice as deep
        d[deep] = EXHALE_MM + 2.0 * (d[deep] - EXHALE_MM)
        rb = RecordedBreathing(BreathingTrace.from_arrays(t, d))
        assert rb.fraction(42.0) == pytest.approx(2.0, abs=0.05)
        assert rb.fraction(46.0) == pytest.approx(1.0, abs=0.05)

    def test_continues_beyond_both_ends_continuously(self, good: BreathingTrace) -> None:
        rb = RecordedBreathing(good, rate_hz=200.0)
        L = rb.loop_s
        joins = np.array([rb.loop_start_s, rb.loop_end_s, rb.loop_end_s + L, rb.loop_start_s - L])
        eps = 1e-9
        for f in (rb.fraction, rb.fraction_dot, rb.lateral):
            np.testing.assert_allclose(f(joins + eps), f(joins - eps), atol=1e-6)
        # Copies repeat the loop (up to the smooth level correction, 0 here: levels equal).
        t = np.linspace(rb.loop_start_s, rb.loop_end_s, 1001)
        np.testing.assert_allclose(rb.fraction(t + 3 * L), rb.fraction(t), atol=0.02)
        np.testing.assert_allclose(rb.fraction(t - 2 * L), rb.fraction(t), atol=0.02)
        # The events continue with the copies.
        peaks = rb.inhalation_peaks(-200.0, 1000.0)
        assert np.all(np.diff(peaks) > 2.0)
        np.testing.assert_allclose(rb.fraction(peaks), 1.0, atol=0.05)

    def test_drifting_trace_joins_continuously(self) -> None:
        t, d = synthetic(duration_s=100.0)
        d = d + 1.5 * t / 60.0  # 1.5 mm/min: the loop's ends differ by ~2.4 mm
        rb = RecordedBreathing(BreathingTrace.from_arrays(t, d))
        end, length = rb.loop_end_s, rb.loop_s
        for j in (end, end + length, rb.loop_start_s, rb.loop_start_s - length):
            assert rb.fraction(j + 1e-9) == pytest.approx(rb.fraction(j - 1e-9), abs=1e-6)
            assert rb.fraction_dot(j + 1e-9) == pytest.approx(rb.fraction_dot(j - 1e-9), abs=1e-5)
        # Inside the loop the drift is kept (it is the patient's).
        assert rb.fraction(rb.loop_end_s) - rb.fraction(rb.loop_start_s) > 0.15

    def test_analytic_derivatives_and_lateral(self, good: BreathingTrace) -> None:
        rb = RecordedBreathing(good)
        t = np.linspace(-50.0, 300.0, 7001)
        for f, df in ((rb.fraction, rb.fraction_dot), (rb.fraction_dot, rb.fraction_ddot)):
            scale = np.max(np.abs(df(t)))
            np.testing.assert_allclose(df(t), central(f, t), atol=1e-5 * scale)
        scale = np.max(np.abs(rb.lateral_dot(t)))
        np.testing.assert_allclose(rb.lateral_dot(t), central(rb.lateral, t), atol=1e-5 * scale)
        lat = rb.lateral(t)
        assert np.all(np.abs(lat) < 1.0) and lat.max() > 0.8 and lat.min() < -0.8
        # positive while inhaling, negative while exhaling
        v = rb.fraction_dot(t)
        fast = np.abs(v) > 0.2 * np.max(np.abs(v))
        assert np.all(np.sign(lat[fast]) == np.sign(v[fast]))

    def test_drives_physiology(self, good: BreathingTrace) -> None:
        points = MotionPoints((0, 0, 0), (0, 0, 0.01), (0, 0.05, -0.1), (0, 0.05, -0.12))
        ph = Physiology(points, RecordedBreathing(good), hysteresis_mm=2.0)
        t = np.linspace(0.0, 60.0, 601)
        np.testing.assert_allclose(ph.skin_height(t), 0.01 * ph.breathing.fraction(t))
        assert np.all(np.isfinite(ph.focus_acc(t)))

    def test_bad_arguments(self, good: BreathingTrace) -> None:
        with pytest.raises(InvalidInputError, match="rate_hz"):
            RecordedBreathing(good, rate_hz=1.0)
        with pytest.raises(BreathingTraceError, match="BreathingTrace"):
            RecordedBreathing("calm.csv")  # type: ignore[arg-type]
        with pytest.raises(InvalidInputError, match="offset"):
            RecordedBreathing(good)._events(1.5, 0.0, 10.0)
