"""core/velocity_filter.py: a velocity consistent with the position estimate."""
from __future__ import annotations

import math

import numpy as np
import pytest

from quad_geometric_control.core.types import RigidBodyState
from quad_geometric_control.core.velocity_filter import ConsistentVelocity

I3 = np.eye(3)


def _circle(t, r=1.0, w=1.0):
    """A horizontal circle (NED) and its velocity."""
    return (np.array([r * math.cos(w * t), r * math.sin(w * t), -1.0]),
            np.array([-r * w * math.sin(w * t), r * w * math.cos(w * t), 0.0]))


def _run(filt, times, motion, bias):
    """Feed (b, v + bias(t)) at ``times``; returns [(t, v_true, v_out, δ̂)]."""
    out = []
    for t in times:
        b, v = motion(t)
        s = filt.filter(RigidBodyState(R=I3, b=b, v=v + bias(t), Omega=np.zeros(3), t=t))
        out.append((t, v, s.v, filt.correction))
        assert np.array_equal(s.b, b)                      # the position passes unchanged
    return out


def _jittered_times(rng, T):
    """Telemetry as PX4 sends it here: samples 20–33 ms apart."""
    return np.cumsum(rng.uniform(0.020, 0.033, size=int(T / 0.02)))


def test_a_constant_bias_is_learnt_and_removed():
    """δ̂ → δ with the error (1 + ωt) e^(−ωt) δ: at 0.5 Hz after 6 s, 1.3e-7 of δ. What
    stays is the trapezoid rule's O(jerk Δt³/12) per step (jerk 1 m/s³ on this circle:
    3e-6 m a step, a residual velocity of the order of 1e-4 m/s): 2e-3 m/s bounds both."""
    rng = np.random.default_rng(1)
    dv = np.array([0.15, -0.1, 0.05])
    out = _run(ConsistentVelocity(0.5), _jittered_times(rng, 8.0), _circle, lambda t: dv)
    late = [o for o in out if o[0] > 6.0]
    assert late
    for t, v, v_out, d in late:
        assert np.linalg.norm(v_out - v) < 2e-3
        assert np.linalg.norm(d - dv) < 2e-3
    early = out[5]
    assert np.linalg.norm(early[2] - early[1]) > 0.1          # it did have to learn it


def test_a_consistent_estimate_passes_through():
    """No bias and a fast motion (0.5 m at 1 Hz: 3.1 m/s, jerk 124 m/s³), learning on
    throughout (no acceleration gate): the correction stays at the integration residual,
    124 × 0.033³/12 ≈ 4e-4 m a step → below 0.02 m/s."""
    rng = np.random.default_rng(2)
    out = _run(ConsistentVelocity(0.5, max_accel=math.inf), _jittered_times(rng, 6.0),
               lambda t: _circle(t, r=0.5, w=2.0 * math.pi), lambda t: np.zeros(3))
    assert max(np.abs(o[3]).max() for o in out) < 0.02


@pytest.mark.parametrize('f_ratio', [0.1, 1.0, 4.0])
def test_what_is_left_of_a_varying_bias_is_the_high_pass(f_ratio):
    """δ(t) = A sin(2π f t): δ − δ̂ = s(s + k₁)/(s² + k₁ s + k₂) δ, k₁ = 2ω_c, k₂ = ω_c²;
    ×0.2 at a tenth of the corner, ×1.1 at the corner, ~1 above. Fixed Δt = 5 ms
    (ω_c Δt = 0.016, f = 4 f_c: 0.06): the discretisation moves the gain by O(ωΔt)² < 1 %;
    3 % allowed. Amplitude over the last two periods (the transient has decayed:
    e^(−ω_c t) < 1e-6 after 4.4 s of 0.5 Hz)."""
    fc, A = 0.5, 0.1
    f = f_ratio * fc
    wc, w = 2.0 * math.pi * fc, 2.0 * math.pi * f
    s = 1j * w
    gain = abs(s * (s + 2 * wc) / (s * s + 2 * wc * s + wc * wc))
    T = 5.0 + 2.0 / f
    times = np.arange(1, int(T / 0.005) + 1) * 0.005
    out = _run(ConsistentVelocity(fc), times, lambda t: _circle(t, w=0.3),
               lambda t: np.array([A * math.sin(w * t), 0.0, 0.0]))
    resid = np.array([o[2][0] - o[1][0] for o in out if o[0] > T - 2.0 / f])
    assert np.max(np.abs(resid)) == pytest.approx(A * gain, rel=0.03)


def _climb(t, T=1.1, H=1.0):
    """A 1 m takeoff in 1.1 s (quintic, from t = 0.5 s), NED: position and velocity."""
    x = min(max(t - 0.5, 0.0) / T, 1.0)
    p = H * (10 * x ** 3 - 15 * x ** 4 + 6 * x ** 5)
    v = H * (30 * x ** 2 - 60 * x ** 3 + 30 * x ** 4) / T
    return np.array([0.0, 0.0, -p]), np.array([0.0, 0.0, -v])


def test_an_estimate_lagging_in_a_hard_climb_is_not_learnt_as_a_bias():
    """An EKF whose position lags the truth (first order, 0.15 s) while its velocity does
    not, in a 0.5 g takeoff: v_e − ḃ_e reaches ~0.15 s × 4.8 m/s² ≈ 0.7 m/s, a dynamic lag,
    not a bias. Learnt (no gate) δ̂ reaches 0.38 m/s in the climb — it would take that much
    of the velocity's damping out of eq. (17) as the vehicle decelerates. With a gate at
    2.5 m/s² (the default, 8, lets the helix's 5–6 m/s² learn) the innovation is not used while the vehicle accelerates hard: δ̂
    stays at a third of that and returns to 0 once the estimate has caught up."""
    out = {}
    for max_accel in (2.5, math.inf):
        f = ConsistentVelocity(1.0, max_accel=max_accel)
        lagged, peak = 0.0, 0.0
        for k in range(1, 200):
            t = 0.02 * k
            b, v = _climb(t)
            lagged += 0.02 / (0.15 + 0.02) * (b[2] - lagged)
            f.filter(RigidBodyState(R=I3, b=np.array([0.0, 0.0, lagged]), v=v,
                                    Omega=np.zeros(3), t=t))
            peak = max(peak, abs(f.delta[2]))
        out[max_accel] = (peak, f.held, abs(f.delta[2]))
    assert out[math.inf][0] > 0.3 and out[math.inf][1] == 0
    assert out[2.5][0] < 0.15 and out[2.5][1] > 10
    assert out[2.5][2] < 1e-3                                # back to 0 once consistent


def test_clamp_gap_and_validation():
    f = ConsistentVelocity(1.0, max_correction=0.5)
    b, v = np.zeros(3), np.zeros(3)
    for k in range(400):                                     # a 2 m/s error, clamped
        f.filter(RigidBodyState(R=I3, b=b, v=v + 2.0, Omega=v, t=0.02 * k))
    np.testing.assert_allclose(f.correction, 0.5)
    f.filter(RigidBodyState(R=I3, b=b + 5.0, v=v, Omega=v, t=20.0))   # a 12 s gap
    assert f.resets == 1
    np.testing.assert_allclose(f.correction, 0.5)            # the estimator's error persists
    f.filter(RigidBodyState(R=I3, b=b, v=v, Omega=v, t=10.0))          # time going back
    assert f.resets == 2
    with pytest.raises(ValueError, match='corner_hz'):
        ConsistentVelocity(0.0)
    with pytest.raises(ValueError, match='too high'):
        ConsistentVelocity(2.0, max_dt_s=0.1)
