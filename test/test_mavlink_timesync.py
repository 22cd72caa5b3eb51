"""TIMESYNC offset estimation against simulated clocks with known offset and delays."""
import numpy as np
import pytest

from quad_geometric_control.mavlink.timesync import TimesyncEstimator


def exchange(est, t_local_ns, offset_ns, d_up_ns, d_down_ns):
    """One request/answer: local sends at t_local, remote (= local − offset) answers."""
    tc1, ts1 = est.make_request(t_local_ns)
    assert tc1 == 0
    remote_at_arrival = t_local_ns + d_up_ns - offset_ns
    return est.handle(remote_at_arrival, ts1, t_local_ns + d_up_ns + d_down_ns)


def test_symmetric_delay_gives_exact_offset():
    est = TimesyncEstimator()
    for k in range(5):
        exchange(est, 1_000_000_000 + k * 100_000_000, offset_ns=-7_250_000_000,
                 d_up_ns=400_000, d_down_ns=400_000)
    assert est.converged
    assert est.offset_ns == pytest.approx(-7_250_000_000, abs=1)
    assert est.rtt_ns == 800_000
    assert est.remote_to_local_s(10.0) == pytest.approx(10.0 - 7.25)


def test_asymmetric_delay_error_is_half_the_asymmetry_and_jitter_is_filtered():
    rng = np.random.default_rng(3)
    est = TimesyncEstimator(alpha=0.1)
    for k in range(200):
        up = int(rng.uniform(100_000, 900_000))
        down = int(rng.uniform(100_000, 900_000)) + 200_000
        exchange(est, k * 50_000_000, offset_ns=123_456_789, d_up_ns=up, d_down_ns=down)
    # offset sample = true + (down − up)/2: a mean asymmetry of 0.2 ms biases the estimate
    # by +0.1 ms; the ±0.4 ms jitter of single samples is filtered to well below that
    assert est.offset_ns == pytest.approx(123_456_789 + 100_000, abs=50_000)


def test_long_round_trips_rejected_and_requests_answered():
    est = TimesyncEstimator(max_rtt_ns=10_000_000)
    assert exchange(est, 0, 0, 6_000_000, 6_000_000) is None
    assert est.offset_ns is None and est.rejected == 1
    assert est.handle(0, 42, now_ns=1000) == (1000, 42)        # somebody's request: answer
    assert est.handle(5, 999, now_ns=1000) is None             # answer to someone else


def test_clock_jump_resets_after_repeated_samples():
    est = TimesyncEstimator(max_jumps=3)
    for k in range(5):
        exchange(est, k * 10**8, 0, 1000, 1000)
    assert est.offset_ns == pytest.approx(0, abs=1)
    for k in range(3):                                        # remote rebooted: offset 5 s
        exchange(est, 10**9 + k * 10**8, 5 * 10**9, 1000, 1000)
    assert est.offset_ns == pytest.approx(5e9, abs=1)
