"""core/metrics.py: the latency bookkeeping of a stepped loop (the simulator node's)."""
import pytest

from quad_geometric_control.core.metrics import StepLatency, latency_stats


def test_step_latency_counts_from_the_first_publication_and_skips_step_zero():
    lat = StepLatency(window=3)
    lat.published(0, 10.0)
    lat.answered(0, 12.0)                 # t_0 waits for discovery: not the loop's latency
    lat.published(1, 12.0)
    lat.published(1, 12.5)                # a re-publication keeps the first time
    lat.answered(1, 12.004)
    assert list(lat.samples) == [pytest.approx(0.004)]
    for k in (2, 3, 4):
        lat.published(k, 12.0 + k)
    assert lat.published_at(1) is None    # out of the window: a late answer is not matched
    lat.answered(1, 20.0)
    lat.answered(4, 16.002)
    st = lat.stats()
    assert st['latency_samples'] == 2 and st.keys() == {'latency_samples',
                                                        *latency_stats([1.0]).keys()}
    assert st['latency_median_ms'] == pytest.approx(3.0)
    assert st['latency_max_ms'] == pytest.approx(4.0)


def test_step_latency_keeps_the_newest_samples_only():
    lat = StepLatency(keep=2)
    for k in range(1, 5):
        lat.published(k, float(k))
        lat.answered(k, k + 0.001 * k)
    assert [round(x * 1e3) for x in lat.samples] == [3, 4]
    assert StepLatency().stats() == {'latency_samples': 0}
