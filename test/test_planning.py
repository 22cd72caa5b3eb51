"""Tests of core.planning (issue 13, items 1, 2, 5): plans stay within their documented
bound of the hull of their start region and waypoints, whatever the spacing and whatever
the start state; near-duplicates merged; sanity bounds and geofence.

The bound is checked independently of the planner: dense samples of the plan, the
distance to the *global* hull of the start region (the braking manoeuvre, densely
sampled) and the given waypoints, by a non-negative least-squares solve (scipy's NNLS
with the simplex constraint as a heavily weighted row), not by core/hull.py.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import nnls

from quad_geometric_control.core import planning as pl
from quad_geometric_control.core.guidance import Guidance
from quad_geometric_control.core.hull import hull_distance, segment_distance
from quad_geometric_control.core.planning import (BRAKING_DISTANCE_FACTOR, Geofence, PlanLimits,
                                                  PlanRejected, braking_manoeuvre,
                                                  plan_waypoints)
from quad_geometric_control.core.trajectory import (HoverTrajectory, WaypointTrajectory,
                                                    allocate_times, neighbour_floor)
from quad_geometric_control.core.types import FlatOutput

HOVER = np.array([0.0, 0.0, -1.0])
V_MAX, A_MAX = 2.0, 3.0
LIMITS = PlanLimits(v_max=V_MAX, a_max=A_MAX)
PROPERTY = settings(max_examples=40, deadline=None, derandomize=True, phases=[__import__("hypothesis").Phase.generate],
                    suppress_health_check=[HealthCheck.too_slow])
# NNLS weight of the row Σλ = 1: the constraint then holds to ~1/W² relative, so the
# reference distance is exact to ~1e-9 m at the scales here (10 m).
W_SIMPLEX = 1e6
# Tolerance on the bound: the reference distance's error (above) plus round-off of the
# polynomial evaluation (coefficients ~1e2 m, ε ~ 2e-16, Horner with 8 terms).
TOL_M = 1e-7


def start_state(b=HOVER, v=(0, 0, 0), a=(0, 0, 0), j=(0, 0, 0), t=0.0, yaw=0.0) -> FlatOutput:
    return FlatOutput(t=t, b=np.array(b, dtype=float), v=np.array(v, dtype=float),
                      a=np.array(a, dtype=float), j=np.array(j, dtype=float),
                      s=np.zeros(3), yaw=yaw, yaw_rate=0.0, yaw_acc=0.0)


def hull_distance_reference(x: np.ndarray, P: np.ndarray) -> float:
    """Distance from x (3,) to conv(P) (m, 3) by NNLS: min |Pᵀλ − x|, λ ≥ 0, Σλ = 1."""
    A = np.vstack([P.T, W_SIMPLEX * np.ones(P.shape[0])])
    lam, _ = nnls(A, np.concatenate([x, [W_SIMPLEX]]), maxiter=5000)
    return float(np.linalg.norm(P.T @ lam - x))


def polyline_distance(b: np.ndarray, chain: np.ndarray) -> np.ndarray:
    """Distance of each sample b (N, 3) to the polyline ``chain``: an upper bound of the
    distance to any hull that contains the chain."""
    up = np.full(b.shape[0], np.inf)
    for p, q in zip(chain[:-1], chain[1:]):
        up = np.minimum(up, segment_distance(b, p, q))
    return up


def assert_within_bound(plan, start: FlatOutput, waypoints: np.ndarray, n: int = 3000):
    """Every sample of the plan within plan.bound_m of the global hull; the bound is the
    documented one."""
    traj = plan.trajectory
    L = np.linalg.norm(np.diff(np.vstack([start.b, waypoints]), axis=0), axis=1).max()
    assert plan.bound_m == pytest.approx(max(1e-3, min(0.25, 0.1 * L)), rel=1e-12)
    ts = np.union1d(np.linspace(traj.t_start, traj.t_end, n), traj.times)
    b = traj.sample_many(ts)['b']
    if plan.braking is not None:
        br = plan.braking
        region = br.sample_many(np.linspace(br.t_start, br.t_end, 400))['b']
        # the braking manoeuvre starts at the start state and ends at rest
        s0, s1 = br.sample(br.t_start), br.sample(br.t_end)
        np.testing.assert_allclose(s0.b, start.b, atol=1e-9)
        np.testing.assert_allclose(s0.v, start.v, atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(s1.v) + np.linalg.norm(s1.a), 0, atol=1e-9)
    else:
        region = np.asarray(start.b, dtype=float)[None, :]
    P = np.vstack([region, waypoints])
    chain = np.vstack([region, waypoints])
    d = polyline_distance(b, chain)
    for i in np.flatnonzero(d > plan.bound_m):
        d[i] = hull_distance_reference(b[i], P)
    worst = float(d.max())
    assert worst <= plan.bound_m + TOL_M, (worst, plan.bound_m, plan.notes)
    return worst


def assert_limits(plan, v_max=V_MAX, a_max=A_MAX, slack=1e-6):
    traj = plan.trajectory
    v = traj.segment_max_norms(1)
    a = traj.segment_max_norms(2)
    first = 1 if plan.braked else 0       # the braking segment may need the start's own
    assert np.all(v[first:] <= v_max * (1 + slack)), v.max()
    assert np.all(a[first:] <= a_max * (1 + slack)), a.max()


# ------------------------------------------------------------------ item 1: near-duplicates
@pytest.mark.parametrize('eps, before_m', [(1e-9, 464.0), (1e-6, 14.8), (1e-5, 4.1)])
def test_near_duplicate_waypoints_are_merged_and_the_plan_stays_put(eps, before_m):
    """Issue 13 item 1: two waypoints eps apart sent the plan `before_m` away; merged, the
    1 m move is one rest-to-rest segment: a straight line, no excursion at all."""
    wps = np.array([HOVER + [1.0, 0, 0], HOVER + [1.0 + eps, 0, 0]])
    plan = plan_waypoints(start_state(), wps, None, None, LIMITS)
    assert any('merged' in n for n in plan.notes)
    assert plan.trajectory.points.shape[0] == 2
    worst = assert_within_bound(plan, start_state(), wps)
    assert worst < 1e-9 < before_m
    # the minimum-time rest-to-rest segment of 1 m at a_max: a few seconds, not 39 s
    assert plan.trajectory.t_end < 2.0


def test_merge_distance_is_a_parameter_in_metres():
    wps = np.array([HOVER + [1.0, 0, 0], HOVER + [1.02, 0, 0]])
    merged = plan_waypoints(start_state(), wps, None, None,
                            PlanLimits(V_MAX, A_MAX, merge_m=0.05))
    kept = plan_waypoints(start_state(), wps, None, None, LIMITS)       # 1 cm
    assert merged.trajectory.points.shape[0] == 2
    assert kept.trajectory.points.shape[0] == 3
    assert_within_bound(kept, start_state(), wps)


def test_waypoints_all_at_the_start_are_rejected_with_the_reason():
    with pytest.raises(PlanRejected, match='merge_distance'):
        plan_waypoints(start_state(), [HOVER + [0.003, 0, 0]], None, None, LIMITS)


def test_timed_near_duplicates_hold_there():
    """With arrival times, two (nearly) equal waypoints mean: arrive, wait, leave."""
    wps = np.array([HOVER + [1.0, 0, 0], HOVER + [1.0, 0.0001, 0], HOVER + [1.0, 1.0, 0]])
    plan = plan_waypoints(start_state(), wps, [3.0, 6.0, 9.0], None, LIMITS)
    traj = plan.trajectory
    for t in np.linspace(3.0, 6.0, 31):
        s = traj.sample(t)
        np.testing.assert_allclose(s.b, HOVER + [1.0, 0, 0], atol=1e-9)
        np.testing.assert_allclose(s.v, 0.0, atol=1e-9)
    assert set(plan.stops) >= {0, 1}
    assert_within_bound(plan, start_state(), wps)


def test_time_floor_is_the_closed_form_of_its_definition():
    rng = np.random.default_rng(3)
    for _ in range(50):
        T = np.exp(rng.uniform(-6, 3, rng.integers(1, 12)))
        F = neighbour_floor(T, 0.5)
        # the smallest T' ≥ T with T'_k ≥ ½ max(T'_{k−1}, T'_{k+1}): a fixed point ...
        nb = np.maximum(np.r_[0.0, F[:-1]], np.r_[F[1:], 0.0])
        assert np.all(F >= T) and np.all(F >= 0.5 * nb * (1 - 1e-12))
        # ... and every entry is forced by some T_j (not larger than needed)
        k = np.arange(T.size)
        np.testing.assert_allclose(F, np.max(T[None, :] * 0.5 ** np.abs(k[:, None] - k),
                                             axis=1), rtol=1e-12)


def test_a_stop_makes_the_segments_on_both_sides_straight_lines():
    pts = np.array([[0, 0, 0], [1.0, 0, 0], [1.0, 1.0, 0], [0, 1.0, 0.5]])
    tr = WaypointTrajectory.from_limits(pts, V_MAX, A_MAX, stops=[1, 2])
    for k, (p, q) in enumerate(zip(pts[:-1], pts[1:])):
        ts = np.linspace(tr.times[k], tr.times[k + 1], 200)
        b = tr.sample_many(ts)['b']
        assert segment_distance(b, p, q).max() < 1e-12
    for t in tr.times[1:3]:
        s = tr.sample(t)
        assert np.linalg.norm(s.v) + np.linalg.norm(s.a) + np.linalg.norm(s.j) < 1e-9


# ------------------------------------------------------------ the bound, over random sets
@st.composite
def waypoint_sets(draw):
    """1–6 waypoints from the hover point: steps of lengths from 1 nm to 5 m, some exact
    or near reversals of the previous step."""
    n = draw(st.integers(1, 6))
    pts, prev = [], HOVER.copy()
    last_step = np.array([1.0, 0.0, 0.0])
    for _ in range(n):
        length = draw(st.sampled_from([1e-9, 1e-6, 1e-3, 0.02, 0.3, 1.0, 2.5, 5.0]))
        kind = draw(st.sampled_from(['random', 'random', 'reverse', 'near_reverse']))
        if kind == 'random':
            d = np.array(draw(st.tuples(*[st.floats(-1, 1)] * 3)))
            d = d / np.linalg.norm(d) if np.linalg.norm(d) > 1e-3 else np.array([0, 1.0, 0])
        elif kind == 'reverse':
            d = -last_step / np.linalg.norm(last_step)
        else:
            d = -last_step / np.linalg.norm(last_step) + np.array([0.0, 0.15, 0.05])
            d /= np.linalg.norm(d)
        step = length * d
        prev = prev + step
        last_step = step if length > 0.01 else last_step
        pts.append(prev.copy())
    return np.array(pts)


@st.composite
def start_states(draw, v_max=V_MAX, a_max=A_MAX, j_max=10.0):
    """At rest, or moving with |v| ≤ v_max, |a| ≤ a_max, |j| ≤ j_max."""
    if draw(st.booleans()):
        return start_state()

    def ball(r):
        x = np.array(draw(st.tuples(*[st.floats(-1, 1)] * 3)))
        n = np.linalg.norm(x)
        return x / n * r * draw(st.floats(0.0, 1.0)) if n > 1e-6 else np.zeros(3)
    return start_state(v=ball(v_max), a=ball(a_max), j=ball(j_max))


@PROPERTY
@given(wps=waypoint_sets(), start=start_states())
def test_every_plan_stays_within_its_bound_of_the_hull(wps, start):
    try:
        plan = plan_waypoints(start, wps, None, None, LIMITS)
    except PlanRejected as exc:
        # only a Path whose every waypoint is where a resting vehicle already is; at rest
        # for planning also when the start's derivatives are so small that braking from
        # them ends within a micrometre (e.g. v ~ 1e-199 m/s, j ~ 1e-17 m/s³)
        at_rest = not np.any(np.concatenate([start.v, start.a, start.j])) or \
            braking_manoeuvre(start, V_MAX, A_MAX, 'snap', False).trajectory is None
        assert 'merge_distance' in str(exc) and at_rest, (str(exc), start)
        assert np.all(np.linalg.norm(wps - HOVER, axis=1) < 0.01 + 1e-9)
        return
    assert_within_bound(plan, start, wps)
    assert_limits(plan)
    traj = plan.trajectory
    s = traj.sample(traj.t_start)
    for x, y in ((s.b, start.b), (s.v, start.v), (s.a, start.a), (s.j, start.j)):
        np.testing.assert_allclose(x, y, atol=1e-8)
    e = traj.sample(traj.t_end)
    np.testing.assert_allclose(e.b, wps[-1], atol=0.01 + 1e-9)   # the last (merged) waypoint
    np.testing.assert_allclose(e.v, 0.0, atol=1e-9)


# ------------------------------------------------------------------ item 2: any redirect
def _redirect_cases():
    """Issue 13 item 2: 36 redirects at 1.1–1.5 m/s (8 were rejected): a vehicle flying
    a 10 m leg is sent, at three speeds and along two legs, six kinds of new targets."""
    out = []
    for leg in ([10.0, 0.0, 0.0], [0.0, 10.0, 0.0]):
        g = Guidance(HoverTrajectory(HOVER), V_MAX, A_MAX, a_vehicle=9.0)
        tr = g.replan(np.array([HOVER + leg]), None, None, 0.0)
        ts = np.linspace(0.0, tr.t_end, 4000)
        speed = np.linalg.norm(tr.sample_many(ts)['v'], axis=1)
        for v in (1.1, 1.3, 1.5):
            t = float(ts[np.argmax(speed >= v)])
            now = tr.sample(t)
            ahead = now.v / np.linalg.norm(now.v)
            side = np.cross(ahead, [0.0, 0.0, 1.0])
            for name, d in (('ahead 5 m', 5 * ahead), ('back 5 m', -5 * ahead),
                            ('side 5 m', 5 * side), ('up 2 m', [0, 0, -2.0]),
                            ('ahead 0.1 m', 0.1 * ahead), ('home', HOVER - now.b)):
                out.append((tr, t, name, now.b + d))
    return out


def test_every_redirect_of_issue_13_is_planned():
    cases = _redirect_cases()
    assert len(cases) == 36
    for tr, t, name, target in cases:
        g = Guidance(tr, V_MAX, A_MAX, a_vehicle=9.0)
        plan = g.plan(np.array([target]), None, None, t)
        start = g.sample(t)
        assert_within_bound(plan, start, np.array([target]), n=800)
        assert_limits(plan)
        np.testing.assert_allclose(plan.trajectory.sample(plan.trajectory.t_end).b, target,
                                   atol=1e-9)


@PROPERTY
@given(start=start_states(j_max=5.0), target=st.tuples(*[st.floats(-8, 8)] * 3),
       n_more=st.integers(0, 2))
def test_a_redirect_from_any_state_within_the_limits_is_never_rejected(start, target,
                                                                       n_more):
    wps = [HOVER + np.array(target)]
    for k in range(n_more):
        wps.append(wps[-1] + np.array([1.0, -0.5 * k, 0.2]))
    wps = np.array(wps)
    if np.linalg.norm(wps[0] - start.b) < 0.01 and not np.any(start.v):
        return  # nothing to do: covered by the merge test
    plan = plan_waypoints(start, wps, None, None, LIMITS)
    assert_within_bound(plan, start, wps, n=1500)
    assert_limits(plan)


def test_braking_distance_is_the_documented_multiple_of_v2_over_2a():
    for order in ('snap', 'jerk'):
        for v in (0.3, 1.0, 2.0):
            br = braking_manoeuvre(start_state(v=(v, 0, 0)), V_MAX, A_MAX, order)
            d = np.linalg.norm(br.b_stop - HOVER)
            assert d / (v * v / (2 * A_MAX)) == pytest.approx(BRAKING_DISTANCE_FACTOR[order],
                                                              rel=1e-5)
            # straight ahead, and a_max is what binds
            np.testing.assert_allclose((br.b_stop - HOVER)[1:], 0.0, atol=1e-12)
            vm, am = br.trajectory.max_speed_accel()
            assert am == pytest.approx(A_MAX, rel=1e-5) and vm <= v * (1 + 1e-9)


def test_a_start_beyond_the_limits_brakes_first_with_the_reason():
    """Leaving the paper's helix: centripetal acceleration 0.6 π² = 5.9 m/s² > a_max."""
    from quad_geometric_control.core.trajectory import HelixTrajectory
    g = Guidance(HelixTrajectory(), V_MAX, A_MAX, a_vehicle=9.0)
    start = g.sample(1.3)
    assert np.linalg.norm(start.a) > A_MAX
    plan = g.plan(np.array([[0.0, 0.0, -2.0]]), None, None, 1.3)
    assert plan.braked and any('beyond v_max/a_max' in n for n in plan.notes)
    assert_within_bound(plan, start, np.array([[0.0, 0.0, -2.0]]))
    assert_limits(plan)


# ---------------------------------------------------------- item 5: bounds and geofence
@pytest.mark.parametrize('point, match', [
    ([10_000.0, 0.0, -1.0], r'poses\[1\] is 1e\+04 m from the origin.*max_distance = 1000 m'),
    ([0.0, 0.0, -1e9], r'poses\[1\] is 1e\+09 m from the origin'),
])
def test_sanity_bound_rejects_far_waypoints(point, match):
    with pytest.raises(PlanRejected, match=match):
        plan_waypoints(start_state(), [HOVER + [1, 0, 0], point], None, None, LIMITS)


FENCE = Geofence(max_horizontal_m=7.0, altitude_min_m=0.5, altitude_max_m=3.0)


@pytest.mark.parametrize('point, match', [
    ([5.0, 5.0, -1.0], r'poses\[0\] is outside the geofence: 7.1 m from the origin'),
    ([1.0, 0.0, -3.5], r'poses\[0\] is outside the geofence: at altitude 3.5 m'),
    ([1.0, 0.0, 0.0], r'at altitude -0.0 m|at altitude 0.0 m'),
])
def test_geofence_rejects_waypoints_outside(point, match):
    with pytest.raises(PlanRejected, match=match):
        plan_waypoints(start_state(), [point], None, None,
                       PlanLimits(V_MAX, A_MAX, geofence=FENCE))


def test_geofence_holds_on_the_plan_between_waypoints():
    """Climbing to the fence's ceiling, then along it: the corner swings above the ceiling
    (within the excursion bound); a stop keeps the plan in (the fence is convex, so the
    polyline between waypoints inside it is inside)."""
    wps = np.array([[1.5, 0.0, -2.0], [3.0, 0.0, -3.0], [6.0, 0.0, -3.0]])
    free = plan_waypoints(start_state(), wps, None, None, LIMITS)
    s = free.trajectory.sample_many(np.linspace(free.trajectory.t_start,
                                                free.trajectory.t_end, 4000))
    assert FENCE.outside(s['b']).any()           # without the fence it would leave it
    plan = plan_waypoints(start_state(), wps, None, None,
                          PlanLimits(V_MAX, A_MAX, geofence=FENCE))
    s = plan.trajectory.sample_many(np.linspace(plan.trajectory.t_start,
                                                plan.trajectory.t_end, 4000))
    assert not FENCE.outside(s['b']).any()
    assert plan.stops


def test_a_vehicle_that_cannot_stop_inside_the_fence_keeps_its_plan():
    fence = Geofence(max_horizontal_m=1.2, altitude_min_m=0.5, altitude_max_m=3.0)
    start = start_state(b=[1.0, 0.0, -1.0], v=[2.0, 0.0, 0.0])  # stops 1.25 m further on
    with pytest.raises(PlanRejected, match='cannot stop inside the geofence'):
        plan_waypoints(start, [[0.0, 0.0, -1.0]], None, None,
                       PlanLimits(V_MAX, A_MAX, geofence=fence))


def test_pose_count_is_capped_with_the_reason():
    wps = HOVER + np.outer(np.arange(1, 12), [0.5, 0, 0])
    with pytest.raises(PlanRejected, match=r'11 poses, more than planning.max_poses = 10'):
        plan_waypoints(start_state(), wps, None, None, PlanLimits(V_MAX, A_MAX, max_poses=10))


# ------------------------------------------------------------------ timed plans
def test_a_timed_plan_that_would_stray_comes_to_rest_and_keeps_its_times():
    sq = HOVER + np.array([[1.5, 0, 0], [1.5, 1.5, 0], [0, 1.5, 0], [0, 0, 0.0]])
    times = [3.0, 6.0, 9.0, 12.0]
    plan = plan_waypoints(start_state(), sq, times, None, LIMITS)
    np.testing.assert_allclose(plan.trajectory.times, [0.0] + times)
    assert plan.stops and any('comes to rest' in n for n in plan.notes)
    assert_within_bound(plan, start_state(), sq)


def test_a_timed_plan_beyond_the_limits_is_rejected():
    with pytest.raises(PlanRejected, match=r'the timed plan needs .* m/s, beyond v_max'):
        plan_waypoints(start_state(), [HOVER + [10.0, 0, 0]], [1.0], None, LIMITS)


def test_hull_distance_matches_the_reference():
    rng = np.random.default_rng(5)
    for m in (1, 2, 3, 4, 6):
        for flat in (False, True):
            P = rng.normal(size=(m, 3))
            if flat:
                P[:, 2] = 0.25
            X = rng.normal(size=(40, 3)) * 2
            d = hull_distance(X, P)
            ref = [hull_distance_reference(x, P) for x in X]
            np.testing.assert_allclose(d, ref, atol=1e-7)


def test_allocation_keeps_the_start_state_and_the_limits_with_stops():
    pts = HOVER + np.array([[0, 0, 0], [2.0, 0, 0], [2.0, 2.0, 0], [0, 2.0, 0]])
    d0 = ([1.0, 0.5, 0.0], [0.5, 0.0, 0.0], [0.0, 0.0, 0.0])
    ts = allocate_times(pts, V_MAX, A_MAX, start_derivs=d0, stops=[2])
    tr = WaypointTrajectory(ts, pts, start_derivs=d0, stops=[2])
    v, a = tr.max_speed_accel()
    assert v <= V_MAX * 1.0001 and a <= A_MAX * 1.0001
    # each piece is timed so that one of its limits binds
    for i, j in ((0, 2), (2, 3)):
        vm, am = tr.segment_max_norms(1)[i:j].max(), tr.segment_max_norms(2)[i:j].max()
        assert vm >= 0.99 * V_MAX or am >= 0.99 * A_MAX
    assert not math.isnan(ts.sum())


def test_excursion_check_is_conservative_with_its_sampling_margin():
    """The planner's excursion (local hulls, samples + margin) is never below the true
    distance from the global hull on a dense grid."""
    pts = HOVER + np.array([[1.5, 0, 0], [1.5, 1.5, 0], [0, 1.5, 0], [0, 0, 0.0]])
    knots = np.vstack([HOVER, pts])
    tr = WaypointTrajectory.from_limits(knots, V_MAX, A_MAX)
    bound = pl.excursion_bound(HOVER, pts)
    exc, _, _ = pl._excursions(tr, knots, HOVER[None, :], np.arange(4), False, bound, LIMITS)
    for k in range(4):
        ts = np.linspace(tr.times[k], tr.times[k + 1], 400)
        b = tr.sample_many(ts)['b']
        true = max(hull_distance_reference(x, knots) for x in b[::8])
        assert exc[k] >= true - 1e-9
