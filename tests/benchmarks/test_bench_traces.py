"""bench.traces: neurokit2 airflow integrated to a chest displacement."""

from __future__ import annotations

import numpy as np
import pytest

from bench import traces


@pytest.mark.parametrize("seed", [0, 3, 11])
def test_displacement_grows_with_inhalation(seed):
    t, x = traces.neurokit_trace(seed, duration_s=60.0)
    flow = traces.airflow(seed, 60.0, 25.0, traces.drawn_rate_bpm(seed))
    assert t.shape == x.shape == flow.shape == (1500,)
    volume = np.cumsum(flow) / 25.0
    assert np.corrcoef(x, volume)[0, 1] > 0.9
    # inhalation is positive airflow (breathmetrics: the first half-sine of each breath)
    assert np.corrcoef(np.gradient(x), flow)[0, 1] > 0.95


def test_requested_rate_and_drawn_depth():
    for seed in range(4):
        t, x = traces.neurokit_trace(seed, respiratory_rate_bpm=12.0)
        st = traces.trace_stats(t, x)
        assert st["rate_bpm"] == pytest.approx(12.0, rel=0.1)
        lo, hi = traces.DEPTH_RANGE_MM
        assert lo <= st["depth_mm"] <= hi
        assert st["depth_mm"] == pytest.approx(traces.drawn_depth_mm(seed), rel=1e-9)
        assert np.median(x[x < np.percentile(x, 10)]) < 1.0  # end of exhale near 0


def test_drawn_rate_is_in_range_and_seeded():
    rates = [traces.drawn_rate_bpm(s) for s in range(20)]
    assert all(traces.RATE_RANGE_BPM[0] <= r <= traces.RATE_RANGE_BPM[1] for r in rates)
    assert len(set(rates)) == 20
    t, x = traces.neurokit_trace(5)
    assert traces.trace_stats(t, x)["rate_bpm"] == pytest.approx(traces.drawn_rate_bpm(5), rel=0.1)
    np.testing.assert_array_equal(x, traces.neurokit_trace(5)[1])
    assert not np.array_equal(x, traces.neurokit_trace(6)[1])


def test_variability_matches_the_research_note():
    s = traces.sanity(n=10)
    assert 0.05 < s["period_cv_peaks"] < 0.2  # note: ~10 %
    assert 0.12 < s["amplitude_cv"] < 0.35  # note: ~23 % after integration
