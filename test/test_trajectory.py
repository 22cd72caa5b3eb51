"""Tests of core.trajectory: waypoint splines (eq. 2), analytic references (§6.2), limits."""
import math

import numpy as np
import pytest
import scipy.linalg

from quad_geometric_control.core.trajectory import (
    CircleTrajectory, HelixTrajectory, HoverTrajectory, LemniscateTrajectory,
    WaypointTrajectory, allocate_times, trajectory_from_config)

POINTS = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, -1.0], [2.0, 1.0, -1.5], [2.0, 2.0, -1.0],
                   [1.0, 3.0, -0.5], [0.0, 2.0, 0.0]])
TIMES = np.array([0.0, 1.0, 2.5, 3.0, 4.2, 5.0])
YAWS = np.array([0.0, 1.0, 3.0, -3.0, 2.0, 0.5])  # -3.0 after 3.0 must unwrap to +3.28
ORDERS = {'snap': 4, 'jerk': 3}  # r: the minimised derivative


def _flat(traj, t):
    s = traj.sample(t)
    return [s.b, s.v, s.a, s.j, s.s]


def _before(t):
    return float(np.nextafter(t, -np.inf))


# ------------------------------------------------------------------ interpolation, ends
@pytest.mark.parametrize('order', ORDERS)
def test_passes_through_waypoints_at_their_times(order):
    traj = WaypointTrajectory(TIMES, POINTS, yaws=YAWS, order=order)
    for t, p, y in zip(TIMES, POINTS, np.unwrap(YAWS)):
        s = traj.sample(t)
        np.testing.assert_allclose(s.b, p, rtol=0, atol=1e-9)
        assert s.yaw == pytest.approx(y, abs=1e-9)
        # the left limit too: the knot is interpolated by both neighbouring segments
        np.testing.assert_allclose(traj.sample(_before(t)).b, p, rtol=0, atol=1e-9)


@pytest.mark.parametrize('order', ORDERS)
def test_trajectory_starts_and_ends_at_rest(order):
    r = ORDERS[order]
    traj = WaypointTrajectory(TIMES, POINTS, yaws=YAWS, order=order)
    for t in (TIMES[0], TIMES[-1]):
        for n in range(1, r):
            np.testing.assert_allclose(traj.derivative(t, n), 0.0, atol=1e-9)
        s = traj.sample(t)
        assert abs(s.yaw_rate) < 1e-9 and abs(s.yaw_acc) < 1e-9


def test_start_derivs_are_imposed_and_end_stays_at_rest():
    v0, a0, j0 = np.array([0.8, -0.3, 0.1]), np.array([0.5, 0.2, -1.0]), np.array([2, 0, 1.])
    traj = WaypointTrajectory(TIMES, POINTS, start_derivs=(v0, a0, j0))
    s = traj.sample(TIMES[0])
    np.testing.assert_allclose(s.v, v0, atol=1e-9)
    np.testing.assert_allclose(s.a, a0, atol=1e-9)
    np.testing.assert_allclose(s.j, j0, atol=1e-9)
    e = traj.sample(TIMES[-1])
    for x in (e.v, e.a, e.j):
        np.testing.assert_allclose(x, 0.0, atol=1e-9)
    # missing higher derivatives default to zero
    only_v = WaypointTrajectory(TIMES, POINTS, start_derivs=(v0,))
    np.testing.assert_allclose(only_v.sample(TIMES[0]).a, 0.0, atol=1e-9)


# ------------------------------------------------------------------------- smoothness
@pytest.mark.parametrize('order, n_cont', [('snap', 6), ('jerk', 4)])
def test_derivatives_continuous_at_interior_knots(order, n_cont):
    traj = WaypointTrajectory(TIMES, POINTS, yaws=YAWS, order=order)
    ts = np.linspace(TIMES[0], TIMES[-1], 2001)
    jumps_above = []
    for n in range(n_cont + 2):
        scale = 1.0 + max(np.abs(traj.derivative(t, n)).max() for t in ts)
        for tk in TIMES[1:-1]:
            jump = np.abs(traj.derivative(tk, n) - traj.derivative(_before(tk), n)).max()
            if n <= n_cont:
                assert jump <= 1e-7 * scale, (order, n, tk, jump)
            else:
                jumps_above.append(jump / scale)
    # the first derivative beyond the optimum's smoothness does jump: the check can fail
    assert max(jumps_above) > 1e-3
    for tk in TIMES[1:-1]:
        left, right = traj.sample(_before(tk)), traj.sample(tk)
        for name in ('yaw', 'yaw_rate', 'yaw_acc'):
            assert getattr(left, name) == pytest.approx(getattr(right, name), abs=1e-7)


def _fd_check(traj, ts, h, rtol):
    """v, a, j, s are the central differences of b, v, a, j (and yaw likewise)."""
    up, mid, dn = traj.sample_many(ts + h), traj.sample_many(ts), traj.sample_many(ts - h)
    for f, df in (('b', 'v'), ('v', 'a'), ('a', 'j'), ('j', 's')):
        fd = (up[f] - dn[f]) / (2 * h)
        scale = 1.0 + np.abs(mid[df]).max()
        assert np.abs(fd - mid[df]).max() <= rtol * scale, (f, df)
    if mid['yaw'] is not None:
        for f, df in (('yaw', 'yaw_rate'), ('yaw_rate', 'yaw_acc')):
            fd = (up[f] - dn[f]) / (2 * h)
            assert np.abs(fd - mid[df]).max() <= rtol * (1.0 + np.abs(mid[df]).max())


@pytest.mark.parametrize('order', ORDERS)
def test_waypoint_derivatives_match_finite_differences(order):
    rng = np.random.default_rng(1)
    traj = WaypointTrajectory(TIMES, POINTS, yaws=YAWS, order=order)
    ts = np.sort(rng.uniform(TIMES[0] + 0.01, TIMES[-1] - 0.01, 200))
    _fd_check(traj, ts, 1e-4, 1e-5)


@pytest.mark.parametrize('traj', [
    HelixTrajectory(),
    CircleTrajectory([1.0, -2.0, -3.0], 1.5, -0.7, yaw_mode='tangent', phase=0.3),
    LemniscateTrajectory([0.0, 1.0, -2.0], 2.0, 0.9, yaw=0.4),
], ids=['helix', 'circle', 'lemniscate'])
def test_analytic_derivatives_match_finite_differences(traj):
    ts = np.random.default_rng(2).uniform(0.1, 10.0, 200)
    _fd_check(traj, ts, 1e-4, 1e-6)


def test_sample_and_sample_many_agree():
    rng = np.random.default_rng(3)
    trajs = [WaypointTrajectory(TIMES, POINTS, yaws=YAWS), WaypointTrajectory(TIMES, POINTS),
             HelixTrajectory(yaw=0.2), CircleTrajectory([0, 0, -1], 1.0, 1.0, 'tangent'),
             LemniscateTrajectory([0, 0, -1], 1.0, 1.0), HoverTrajectory([1, 2, -3], 0.5)]
    ts = np.concatenate([rng.uniform(-1.0, 6.0, 50), TIMES])
    for traj in trajs:
        many = traj.sample_many(ts)
        for i, t in enumerate(ts):
            s = traj.sample(t)
            for key in ('b', 'v', 'a', 'j', 's'):
                np.testing.assert_allclose(getattr(s, key), many[key][i], atol=1e-12)
            if many['yaw'] is None:
                assert s.yaw is None
            else:
                assert s.yaw == pytest.approx(many['yaw'][i], abs=1e-12)
                assert s.yaw_rate == pytest.approx(many['yaw_rate'][i], abs=1e-12)


def test_clamped_outside_the_time_span():
    traj = WaypointTrajectory(TIMES + 2.0, POINTS, yaws=YAWS, start_derivs=([1.0, 0, 0],))
    for t, p, y in ((0.0, POINTS[0], YAWS[0]), (100.0, POINTS[-1], np.unwrap(YAWS)[-1])):
        s = traj.sample(t)
        np.testing.assert_array_equal(s.b, p)
        assert s.yaw == pytest.approx(y)
        for x in (s.v, s.a, s.j, s.s):
            np.testing.assert_array_equal(x, 0.0)
        assert s.yaw_rate == 0.0 and s.yaw_acc == 0.0
    helix = HelixTrajectory(t_start=1.0, t_end=3.0)
    np.testing.assert_allclose(helix.sample(0.0).b, [0.0, 0.6, 0.0], atol=1e-15)
    np.testing.assert_allclose(helix.sample(9.0).b, helix.sample(3.0).b, atol=1e-15)
    np.testing.assert_array_equal(helix.sample(9.0).v, 0.0)
    with pytest.raises(ValueError, match='t must be finite'):
        traj.sample(float('nan'))


# ------------------------------------------------------------------------- optimality
def _monomial_qp(times, x, r):
    """Independent min ∫(x^(r))² with only C^(r−1) imposed: monomials in local physical
    time, exact Hessian, KKT solve. Returns (coeffs (M, 2r), Q, A, cost)."""
    M, P = len(times) - 1, 2 * r
    T = np.diff(times)

    def drow(d, tau):  # d-th derivative of [1, t, …, t^(P−1)] at local time tau
        return np.array([math.perm(i, d) * tau ** (i - d) if i >= d else 0.0
                         for i in range(P)])

    Q = np.zeros((P * M, P * M))
    for k in range(M):
        for i in range(r, P):
            for j in range(r, P):
                e = i + j - 2 * r + 1
                Q[P * k + i, P * k + j] = math.perm(i, r) * math.perm(j, r) * T[k] ** e / e
    rows, rhs = [], []

    def con(parts, value):
        row = np.zeros(P * M)
        for k, vec in parts:
            row[P * k:P * k + P] += vec
        rows.append(row)
        rhs.append(value)

    for k in range(M):
        con([(k, drow(0, 0.0))], x[k])
        con([(k, drow(0, T[k]))], x[k + 1])
    for d in range(1, r):
        con([(0, drow(d, 0.0))], 0.0)
        con([(M - 1, drow(d, T[-1]))], 0.0)
        for k in range(1, M):
            con([(k - 1, drow(d, T[k - 1])), (k, -drow(d, 0.0))], 0.0)
    A, b = np.array(rows), np.array(rhs)
    kkt = np.block([[2 * Q, A.T], [A, np.zeros((len(b), len(b)))]])
    sol = np.linalg.lstsq(kkt, np.concatenate([np.zeros(P * M), b]), rcond=None)[0]
    c = sol[:P * M]
    return c.reshape(M, P), Q, A, float(c @ Q @ c)


def _cost(traj, r):
    """∫|b^(r)|² dt by Gauss–Legendre (exact for these polynomials)."""
    nodes, weights = np.polynomial.legendre.leggauss(2 * r)
    key = {3: 'j', 4: 's'}[r]
    total = 0.0
    for t0, t1 in zip(traj.times[:-1], traj.times[1:]):
        ts = 0.5 * (t1 - t0) * nodes + 0.5 * (t0 + t1)
        total += 0.5 * (t1 - t0) * np.sum(weights * np.sum(traj.sample_many(ts)[key] ** 2, 1))
    return total


@pytest.mark.parametrize('order', ORDERS)
def test_optimum_matches_independent_qp_and_is_a_minimum(order):
    r = ORDERS[order]
    times = np.array([0.0, 1.0, 2.7, 3.2])
    x = np.array([0.0, 1.0, -0.5, 2.0])
    points = np.column_stack([x, 0.5 * x ** 2, -x])
    traj = WaypointTrajectory(times, points, order=order)
    ts = np.linspace(0.0, times[-1], 97)
    mine = traj.sample_many(ts)['b']
    cost_qp = 0.0
    for axis in range(3):
        c, Q, A, cost = _monomial_qp(times, points[:, axis], r)
        cost_qp += cost
        k = np.clip(np.searchsorted(times, ts, side='right') - 1, 0, len(times) - 2)
        ref = np.array([np.polynomial.polynomial.polyval(t - times[kk], c[kk])
                        for t, kk in zip(ts, k)])
        np.testing.assert_allclose(mine[:, axis], ref, atol=1e-8)
        # any admissible perturbation (keeps waypoints, ends, C^(r−1)) raises the cost
        null = scipy.linalg.null_space(A)
        rng = np.random.default_rng(axis)
        flat = c.reshape(-1)
        for _ in range(10):
            delta = null @ rng.standard_normal(null.shape[1])
            delta *= 1e-3 / np.abs(delta).max()
            assert (flat + delta) @ Q @ (flat + delta) > cost
    assert _cost(traj, r) == pytest.approx(cost_qp, rel=1e-8)


# ----------------------------------------------------------------------------- helix
def test_helix_is_the_papers_reference_exactly():
    helix = HelixTrajectory()
    assert helix.sample(0.5).yaw is None
    pi = math.pi
    for t in np.random.default_rng(4).uniform(0.0, 20.0, 50):
        s = helix.sample(t)
        sn, cs = math.sin(pi * t), math.cos(pi * t)
        np.testing.assert_allclose(s.b, [0.4 * sn, 0.6 * cs, 0.4 * t], rtol=0, atol=1e-13)
        np.testing.assert_allclose(s.v, [0.4 * pi * cs, -0.6 * pi * sn, 0.4], atol=1e-13)
        np.testing.assert_allclose(s.a, [-0.4 * pi ** 2 * sn, -0.6 * pi ** 2 * cs, 0],
                                   atol=1e-13)
        np.testing.assert_allclose(s.j, [-0.4 * pi ** 3 * cs, 0.6 * pi ** 3 * sn, 0],
                                   atol=1e-12)
        np.testing.assert_allclose(s.s, [0.4 * pi ** 4 * sn, 0.6 * pi ** 4 * cs, 0],
                                   atol=1e-12)
    assert HelixTrajectory(yaw=0.3).sample(2.0).yaw == 0.3


def test_circle_tangent_heading_follows_velocity_and_lemniscate_is_gerono():
    for omega in (0.8, -1.3):
        circ = CircleTrajectory([1.0, 2.0, -3.0], 2.0, omega, yaw_mode='tangent')
        for t in np.linspace(0.0, 10.0, 37):
            s = circ.sample(t)
            assert np.linalg.norm(s.b - [1.0, 2.0, -3.0]) == pytest.approx(2.0)
            heading = math.atan2(s.v[1], s.v[0])
            assert math.remainder(s.yaw - heading, 2 * math.pi) == pytest.approx(0, abs=1e-12)
    lem = LemniscateTrajectory([1.0, -1.0, -2.0], 1.5, 0.7)
    rel = lem.sample_many(np.linspace(0, 20, 300))['b'] - [1.0, -1.0, -2.0]
    x, y = rel[:, 0], rel[:, 1]
    np.testing.assert_allclose(x ** 4, 1.5 ** 2 * (x ** 2 - y ** 2), atol=1e-12)
    np.testing.assert_allclose(rel[:, 2], 0.0)
    hover = HoverTrajectory([1.0, 2.0, -3.0], yaw=0.5)
    s = hover.sample(7.0)
    np.testing.assert_array_equal(s.b, [1.0, 2.0, -3.0])
    assert s.yaw == 0.5 and not np.any(s.v)


def test_waypoint_yaw_takes_the_short_way_round():
    traj = WaypointTrajectory([0.0, 2.0], [[0, 0, 0], [1, 0, 0]], yaws=[3.0, -3.0])
    assert traj.sample(2.0).yaw == pytest.approx(3.0 + (2 * math.pi - 6.0))
    rates = traj.sample_many(np.linspace(0, 2, 101))['yaw_rate']
    assert np.all(rates >= -1e-12) and rates.max() < 0.5


# ------------------------------------------------------------------ time allocation
@pytest.mark.parametrize('order', ORDERS)
@pytest.mark.parametrize('v_max, a_max', [(0.5, 4.0), (5.0, 1.0), (2.0, 2.0)])
def test_allocate_times_respects_limits_with_one_active(order, v_max, a_max):
    traj = WaypointTrajectory.from_limits(POINTS, v_max, a_max, t0=1.5, order=order)
    assert traj.t_start == 1.5
    ts = np.linspace(traj.t_start, traj.t_end, 4000)
    dense = traj.sample_many(ts)
    v_s = np.linalg.norm(dense['v'], axis=1).max()
    a_s = np.linalg.norm(dense['a'], axis=1).max()
    v, a = traj.max_speed_accel()
    # the reported maxima are the true ones: never below the sampled, barely above
    assert v_s <= v * (1 + 1e-12) and v <= v_s * (1 + 1e-4)
    assert a_s <= a * (1 + 1e-12) and a <= a_s * (1 + 1e-4)
    assert v <= v_max * 1.0001 and a <= a_max * 1.0001
    assert v >= 0.9 * v_max or a >= 0.9 * a_max
    np.testing.assert_allclose(traj.times, allocate_times(POINTS, v_max, a_max, t0=1.5,
                                                          order=order))


def test_allocate_times_with_start_derivs():
    start = ([0.6, 0.3, 0.0], [0.5, -0.5, 0.2], [1.0, 0.0, 0.0])
    traj = WaypointTrajectory.from_limits(POINTS, 1.5, 2.0, start_derivs=start)
    v, a = traj.max_speed_accel()
    assert v <= 1.5 * 1.0001 and a <= 2.0 * 1.0001
    assert v >= 0.9 * 1.5 or a >= 0.9 * 2.0
    np.testing.assert_allclose(traj.sample(0.0).v, start[0], atol=1e-9)
    with pytest.raises(ValueError, match='start_derivs'):
        allocate_times(POINTS, 0.5, 2.0, start_derivs=start)  # already too fast


# ------------------------------------------------------------------------ replanning
@pytest.mark.parametrize('order', ORDERS)
def test_replanning_from_current_reference_is_continuous(order):
    old = WaypointTrajectory(TIMES, POINTS, order=order)
    t_r = 2.2
    ref = old.sample(t_r)
    n_start = ORDERS[order] - 1
    start = (ref.v, ref.a, ref.j)[:n_start]
    new_pts = [ref.b, [3.0, 0.0, -2.0], [4.0, -1.0, -2.0]]
    new = WaypointTrajectory([t_r, t_r + 2.0, t_r + 3.5], new_pts, order=order,
                             start_derivs=start)
    replanned = WaypointTrajectory.from_limits(new_pts, 3.0, 4.0, t0=t_r, order=order,
                                               start_derivs=start)
    for traj in (new, replanned):
        s = traj.sample(t_r)
        pairs = [(s.b, ref.b), (s.v, ref.v), (s.a, ref.a), (s.j, ref.j)][:n_start + 1]
        for x, y in pairs:
            np.testing.assert_allclose(x, y, atol=1e-9)
        np.testing.assert_allclose(traj.sample(traj.t_end).b, new_pts[-1], atol=1e-9)


# -------------------------------------------------------------------------- factory
def test_config_factory_builds_each_type():
    helix = trajectory_from_config({'type': 'helix'})
    ref = HelixTrajectory()
    np.testing.assert_array_equal(helix.sample(1.3).b, ref.sample(1.3).b)
    timed = trajectory_from_config({'type': 'waypoints', 'points': POINTS.tolist(),
                                    'times': TIMES.tolist(), 'yaws': YAWS.tolist()})
    np.testing.assert_allclose(timed.sample(2.5).b, POINTS[2], atol=1e-9)
    limited = trajectory_from_config({'type': 'waypoints', 'points': POINTS.tolist(),
                                      'v_max': 2.0, 'a_max': 3.0, 'order': 'jerk'})
    v, a = limited.max_speed_accel()
    assert v <= 2.0 * 1.0001 and a <= 3.0 * 1.0001
    circ = trajectory_from_config({'type': 'circle', 'center': [0, 0, -1], 'radius': 1.0,
                                   'omega': 1.0, 'yaw_mode': 'tangent'})
    assert circ.sample(0.0).yaw == pytest.approx(math.pi / 2)
    lem = trajectory_from_config({'type': 'lemniscate', 'center': [0, 0, -1], 'a': 1.0,
                                  'omega': 0.5})
    assert lem.t_end == math.inf
    assert trajectory_from_config({'type': 'hover', 'point': [0, 0, -1]}).sample(3).yaw is None


@pytest.mark.parametrize('cfg, field', [
    ({'type': 'spiral'}, 'spiral'),
    ({'radius': 1.0}, 'type'),
    ({'type': 'helix', 'radius': 1.0}, 'radius'),
    ({'type': 'circle', 'center': [0, 0, 0], 'radius': 1.0}, 'omega'),
    ({'type': 'waypoints', 'points': [[0, 0, 0], [1, 0, 0]]}, 'v_max'),
    ({'type': 'waypoints', 'points': [[0, 0, 0], [1, 0, 0]], 'times': [0, 1], 'v_max': 1},
     'times'),
    ({'type': 'waypoints', 'times': [0, 1]}, 'points'),
])
def test_config_factory_rejects_bad_configs(cfg, field):
    with pytest.raises(ValueError, match=field):
        trajectory_from_config(cfg)


# -------------------------------------------------------------------------- bad input
NAN_POINTS = POINTS.copy()
NAN_POINTS[3, 1] = np.nan
INF_TIMES = TIMES.copy()
INF_TIMES[2] = np.inf
DUP_POINTS = POINTS.copy()
DUP_POINTS[3] = DUP_POINTS[2]
BAD_TIMES = TIMES.copy()
BAD_TIMES[2] = BAD_TIMES[1]


@pytest.mark.parametrize('make, message', [
    (lambda: WaypointTrajectory(TIMES, NAN_POINTS), r'points\[3\]\[1\] must be finite'),
    (lambda: WaypointTrajectory(INF_TIMES, POINTS), r'times\[2\] must be finite'),
    (lambda: WaypointTrajectory([0.0], [[0, 0, 0]]), 'points must hold at least two'),
    (lambda: WaypointTrajectory(BAD_TIMES, POINTS), r'times\[2\].*not greater than times\[1\]'),
    (lambda: WaypointTrajectory(TIMES, DUP_POINTS), r'points\[3\] duplicates points\[2\]'),
    (lambda: WaypointTrajectory(TIMES, POINTS, yaws=YAWS[:-1]), 'yaws must have one entry'),
    (lambda: WaypointTrajectory(TIMES[:-1], POINTS), 'times must have one entry'),
    (lambda: WaypointTrajectory(TIMES, POINTS[:, :2]), r'points must have shape \(n, 3\)'),
    (lambda: WaypointTrajectory(TIMES, POINTS, yaws=np.full(6, np.nan)), 'yaws'),
    (lambda: WaypointTrajectory(TIMES, POINTS, order='crackle'), 'order'),
    (lambda: WaypointTrajectory(TIMES, POINTS, order='jerk', start_derivs=np.ones((3, 3))),
     'start_derivs'),
    (lambda: WaypointTrajectory(TIMES, POINTS, start_derivs=[[np.nan, 0, 0]]),
     'start_derivs'),
    (lambda: allocate_times(POINTS, 0.0, 1.0), 'v_max must be > 0'),
    (lambda: allocate_times(POINTS, -1.0, 1.0), 'v_max must be > 0'),
    (lambda: WaypointTrajectory.from_limits(POINTS, 1.0, 0.0), 'a_max must be > 0'),
    (lambda: WaypointTrajectory.from_limits(POINTS, np.inf, 1.0), 'v_max must be finite'),
    (lambda: allocate_times(DUP_POINTS, 1.0, 1.0), r'points\[3\] duplicates'),
    (lambda: HelixTrajectory(omega=np.nan), 'omega'),
    (lambda: CircleTrajectory([0, 0, 0], -1.0, 1.0), 'radius'),
    (lambda: CircleTrajectory([0, 0, 0], 1.0, 1.0, yaw_mode='constant'), 'yaw'),
    (lambda: CircleTrajectory([0, 0, 0], 1.0, 0.0, yaw_mode='tangent'), 'omega'),
    (lambda: LemniscateTrajectory([0, 0], 1.0, 1.0), 'center'),
    (lambda: HoverTrajectory([0, 0, 0], t_start=2.0, t_end=1.0), 't_end'),
], ids=lambda x: '' if callable(x) else x)
def test_bad_input_raises_value_error_naming_the_field(make, message):
    with pytest.raises(ValueError, match=message):
        make()


@pytest.mark.parametrize('cfg', [{'type': 'helix'},
                                 {'type': 'waypoints', 'points': [[0, 0, 0], [1, 0, -1]],
                                  'times': [0.0, 2.0], 'yaws': [0.0, 0.5]}])
def test_an_offset_moves_the_plan_and_nothing_else(cfg):
    """trajectory.offset_ned (a fleet vehicle's copy of the plan): b_d + offset at every
    time, before the start and after the end too; derivatives and heading the same."""
    from quad_geometric_control.core.trajectory import trajectory_from_config
    offset = np.array([0.5, 2.0, -1.0])
    a = trajectory_from_config(cfg)
    b = trajectory_from_config(dict(cfg, offset=offset.tolist()))
    for t in (-1.0, 0.0, 0.7, 1.9, 50.0):
        fa, fb = a.sample(t), b.sample(t)
        np.testing.assert_array_equal(fb.b, fa.b + offset)
        for k in ('v', 'a', 'j', 's'):
            np.testing.assert_array_equal(getattr(fb, k), getattr(fa, k))
        assert (fa.yaw, fa.yaw_rate) == (fb.yaw, fb.yaw_rate)
    ts = np.linspace(-1.0, 3.0, 9)
    np.testing.assert_array_equal(b.sample_many(ts)['b'], a.sample_many(ts)['b'] + offset)
    assert (b.t_start, b.t_end, b.has_yaw) == (a.t_start, a.t_end, a.has_yaw)
    with pytest.raises(ValueError, match='must be finite'):
        trajectory_from_config(dict(cfg, offset=[0.0, float('nan'), 0.0]))
    with pytest.raises(ValueError, match='3 finite numbers'):
        trajectory_from_config(dict(cfg, offset=[0.0, 1.0]))
