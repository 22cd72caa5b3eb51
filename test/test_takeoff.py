"""core/takeoff.py: the plan flown from the ground (climb, settle, the clock-ramp join)."""
import math

import numpy as np
import pytest

from quad_geometric_control.core.takeoff import ClockRamp, TakeoffJoin, _smoothstep7
from quad_geometric_control.core.trajectory import trajectory_from_config

# the paper's helix (radii 0.4 / 0.6 m, π rad/s, climbing 0.4 m/s), 20 s
HELIX = dict(type='helix', radius_x=0.4, radius_y=0.6, omega=math.pi, climb_rate=-0.4,
             t_end=20.0)


def _helix():
    return trajectory_from_config(dict(HELIX))


def _fly(tj, t_stop=60.0, dt=0.01, follow=True):
    """Step the takeoff with a vehicle that is exactly on its reference (or, with
    follow=False, sits still at the ground point)."""
    t = 0.0
    ground = np.zeros(3)
    tj.update(t, ground, np.zeros(3), False)
    while t < t_stop and tj.phase != 'plan':
        t += dt
        ref = tj.sample(t)
        b, v = (ref.b, ref.v) if follow else (ground, np.zeros(3))
        tj.update(t, b, v, True)
    return t


def test_clock_ramp_starts_at_rest_and_is_the_plan_shifted_by_half_its_duration_after():
    plan = _helix()
    ramp = ClockRamp(3.0, plan.sample)
    b, v, a, j, s, *_ = ramp.sample(0.0)
    assert np.array_equal(b, plan.sample(0.0).b)
    for d in (v, a, j, s):                  # σ̇ = σ̈ = σ⃛ = σ⁽⁴⁾ = 0 at τ = 0: exactly zero
        assert np.all(d == 0.0)
    assert _smoothstep7(1.0) == (0.5, 1.0, 0.0, 0.0, 0.0)   # R(1) = 1/2, r(1) = 1 exactly
    # no jump at τ = T: across 2e-9 s each of b .. s moves by at most its next derivative
    # (the crackle < 3e3 m/s⁵ bounds them all: test below) times 2e-9 s, plus rounding;
    # a position R(1) ≠ 1/2 would jump by |v| |T R(1) − T/2| ≫ 1e-5 m
    before, after = ramp.sample(3.0 - 1e-9), ramp.sample(3.0 + 1e-9)
    for x, y in zip(before[:5], after[:5]):
        assert np.max(np.abs(x - y)) < 1e-5
    for tau in (3.0, 3.7, 11.25):           # σ̇ = 1, higher derivatives 0: the plan itself
        ref = plan.sample(tau - 1.5)
        got = ramp.sample(tau)
        for x, y in zip(got[:5], (ref.b, ref.v, ref.a, ref.j, ref.s)):
            assert np.array_equal(x, y)


def test_clock_ramp_derivatives_are_the_derivatives_of_its_position():
    """v, a, j, s are d/dτ of b, v, a, j (chain rule to the snap). Central differences at
    spacing h err by ≤ h²/6 · max|next derivative| plus rounding 2 eps |x| / h. The
    crackle of the ramped helix (T = 3 s) is below 3e3 m/s⁵: its terms are the helix's
    derivatives (0.6 πᵏ: 58 m/s⁴, 184 m/s⁵) times products of σ̇ ≤ 1, σ̈ ≤ 2.19/T,
    σ⃛ ≤ 7.5/T², σ⁽⁴⁾, σ⁽⁵⁾ ≤ 840/T⁴ with Faà di Bruno's coefficients (≤ 15), summed. With
    h = 5e-5 s that bounds every check by 1.3e-6 (rounding: < 1e-9); 2e-6 is the
    tolerance. The crackle jumps at τ = 0 and τ = T (r⁗ ≠ 0 there), so the differences
    skip h around them. A term left out of the chain rule (e.g. σ̈ x₁ in a, up to
    2.19/T · 1.9 m/s ≈ 1.4 m/s²) misses by orders more."""
    ramp = ClockRamp(3.0, _helix().sample)
    h = 5e-5
    taus = np.concatenate([np.linspace(0.01, 2.99, 150), np.linspace(3.01, 5.0, 50)])
    for tau in taus:
        lo, mid, hi = ramp.sample(tau - h), ramp.sample(tau), ramp.sample(tau + h)
        for k in range(4):
            fd = (hi[k] - lo[k]) / (2.0 * h)
            assert np.max(np.abs(fd - mid[k + 1])) < 2e-6, (tau, k)


def test_takeoff_shifts_a_ground_level_helix_up_climbs_settles_joins_and_flies_it():
    tj = TakeoffJoin(_helix(), v_max=3.0, a_max=7.0, min_height=1.0, join_s=3.0,
                     climb_v_max=1.0, climb_a_max=2.0)
    _fly(tj)
    assert tj.phase == 'plan'
    # the helix's lowest point is its start (z = 0, climbing): 1 m above the ground point
    assert tj.shift[2] == pytest.approx(-1.0, abs=1e-12)
    assert 'shifted up by 1.00 m' in tj.shift_reason
    phases = [what.split(':')[0] for _, what in tj.events]
    assert phases == ['climb', 'settle', 'join', 'plan']
    # the plan ends its 20 s half the ramp after the wall-clock 20 s
    assert tj.t_end == pytest.approx(tj.t_join + 1.5 + 20.0, abs=1e-12)
    # on the plan: the shifted helix at σ = τ − T/2
    t = tj.t_join + 7.0
    ref, plan = tj.sample(t), _helix().sample(7.0 - 1.5)
    assert np.array_equal(ref.v, plan.v)
    assert np.allclose(ref.b, plan.b + tj.shift, atol=0, rtol=0)
    # the climb reached H at rest: the join starts there
    assert np.allclose(tj.sample(tj.t_join).b, tj.start_point, atol=1e-12)
    assert np.all(tj.sample(tj.t_join).v == 0.0)


def test_join_waits_for_the_vehicle_at_the_start():
    tj = TakeoffJoin(_helix(), v_max=3.0, a_max=7.0, join_s=3.0)
    _fly(tj, t_stop=30.0, follow=False)          # the vehicle never leaves the ground
    assert tj.phase == 'settle' and tj.t_join is None


def test_join_is_lengthened_until_within_the_limits():
    """The helix needs 5.9 m/s² round its circle: with a_max 5.7 (1.05 × is 5.99) a 0.5 s
    ramp (σ̈ v up to 2.19/0.5 · 1.9 m/s² on top of σ̇² a) is too steep and is lengthened
    by 1.5× steps."""
    tj = TakeoffJoin(_helix(), v_max=3.0, a_max=5.7, join_s=0.5)
    _fly(tj)
    assert tj._join.T > 0.5
    v, a = tj._join.max_speed_accel()
    assert a <= 1.05 * 5.7 and v <= 1.05 * 3.0
    assert 'joining it in' in tj.events[2][1]


def test_a_plan_beyond_the_limits_is_joined_over_the_longest_ramp_with_a_warning():
    """The helix needs 5.9 m/s² round its circle on its own: with a_max 3 no ramp brings
    it within 1.05 × a_max. The join is 8 lengthenings long (0.5 · 1.5⁸ = 12.8 s), the log
    line and the plan's end say the ramp flown, and a warning says why."""
    tj = TakeoffJoin(_helix(), v_max=3.0, a_max=3.0, join_s=0.5)
    _fly(tj)
    T = 0.5 * 1.5 ** 8
    assert tj._join.T == pytest.approx(T, rel=1e-12)
    assert f'joining it in {T:.1f} s' in tj.events[2][1]
    assert len(tj.warnings) == 1 and 'exceeds the limits on its own' in tj.warnings[0]
    assert tj.t_end == pytest.approx(tj.t_join + 0.5 * T + 20.0, abs=1e-12)


def test_a_plan_that_ends_inside_the_ramp_ends_where_its_clock_reads_its_end():
    """A 20 s helix joined over a 100 s ramp reaches σ = 20 s well before the ramp ends
    (σ(T) = T/2 = 50 s): t_end is where the ramped clock reads 20 s (τ ≈ 69.0 s), not
    T/2 + 20 s = 70 s."""
    ramp = ClockRamp(100.0, _helix().sample)
    tau = ramp.tau_of(20.0)
    assert 0.0 < tau < 69.5 and ramp.sigma(tau) == pytest.approx(20.0, abs=1e-9)
    assert ramp.tau_of(60.0) == 110.0                   # beyond the ramp: σ + T/2
    tj = TakeoffJoin(_helix(), v_max=3.0, a_max=7.0, join_s=100.0)
    _fly(tj)
    assert tj._join.T == 100.0
    assert tj.t_end == pytest.approx(tj.t_join + tau, abs=1e-9)
