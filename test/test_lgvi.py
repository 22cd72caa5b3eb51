"""Tests of the Lie group variational integrator, eq. (45) (core/plant/lgvi.py).

Physics checked: the implicit F_k solves the LLM equation h(JΩ)^ = F J_d − J_d Fᵀ; R stays
on SO(3) without re-projection; the torque-free body conserves energy (implicit) and
spatial angular momentum (both F choices); second-order agreement with a tight
solve_ivp reference; the explicit F of the paper drifts in energy (NOTES.md item 10);
translational motion under gravity, thrust along −b3 and external forces; the batch
kernel (the fleet's) equals the single-vehicle step and flags the vehicles whose solve
fails; bad inputs are rejected by name.
"""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from quad_geometric_control.core.soa import Scratch
from quad_geometric_control.core.plant.lgvi import (
    LGVI, cayley_so3, lgvi_residual, rigid_body_energy, solve_F_explicit,
    solve_F_implicit, spatial_angular_momentum)
from quad_geometric_control.core.so3 import hat, log_so3
from quad_geometric_control.core.types import RigidBodyState

J_PAPER = np.diag([0.0820, 0.0845, 0.1377])  # NOTES.md item 1
MASS = 4.34
G = 9.81
OMEGA0 = np.array([0.3, 2.0, 0.1])  # near the intermediate axis, NOTES.md item 10
E3 = np.array([0.0, 0.0, 1.0])


def _state(R=None, b=None, v=None, Omega=None, t=0.0):
    z = np.zeros(3)
    return RigidBodyState(
        R=np.eye(3) if R is None else np.asarray(R, float),
        b=z.copy() if b is None else np.asarray(b, float),
        v=z.copy() if v is None else np.asarray(v, float),
        Omega=z.copy() if Omega is None else np.asarray(Omega, float), t=t)


def _full_inertia(rng):
    """A physical, non-diagonal inertia (principal moments obey the triangle inequality)."""
    Q = Rotation.random(random_state=rng).as_matrix()
    return Q @ np.diag([0.07, 0.09, 0.14]) @ Q.T


def _free_body_rhs(J):
    Jinv = np.linalg.inv(J)

    def rhs(_t, y):
        R = y[:9].reshape(3, 3)
        w = y[9:]
        return np.concatenate([(R @ hat(w)).ravel(), Jinv @ np.cross(J @ w, w)])
    return rhs


def _run_free_body(method, T=100.0, h=0.01, J=J_PAPER, Omega0=OMEGA0):
    lg = LGVI(MASS, J, h, g=0.0, method=method)
    s = _state(Omega=Omega0)
    E0 = rigid_body_energy(J, s.Omega)
    pi0 = spatial_angular_momentum(s.R, J, s.Omega)
    n = int(round(T / h))
    e = np.empty(n)
    dpi = np.empty(n)
    iters = np.empty(n, dtype=int)
    tau = np.zeros(3)
    for k in range(n):
        s = lg.step(s, 0.0, tau)
        iters[k] = lg.last_newton_iterations
        e[k] = abs(rigid_body_energy(J, s.Omega) - E0) / E0
        dpi[k] = np.max(np.abs(spatial_angular_momentum(s.R, J, s.Omega) - pi0))
    return dict(state=s, energy_err=e, momentum_err=dpi / np.linalg.norm(pi0), iters=iters)


@pytest.fixture(scope='module')
def free_body_100s():
    return {m: _run_free_body(m) for m in ('implicit', 'explicit')}


# --------------------------------------------------------------------------------------
# F_k
# --------------------------------------------------------------------------------------

def test_cayley_vector_gives_the_rotation_tan_half_angle():
    rng = np.random.default_rng(1)
    for _ in range(20):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        th = rng.uniform(0.0, 3.0)
        F = cayley_so3(math.tan(th / 2) * n)
        assert np.allclose(F, Rotation.from_rotvec(th * n).as_matrix(), atol=1e-14)
        f = math.tan(th / 2) * n
        assert np.allclose(F, (np.eye(3) + hat(f)) @ np.linalg.inv(np.eye(3) - hat(f)),
                           atol=1e-14)


@pytest.mark.parametrize('J_kind', ['paper', 'full'])
def test_implicit_F_solves_the_LLM_matrix_equation(J_kind):
    rng = np.random.default_rng(2)
    J = J_PAPER if J_kind == 'paper' else _full_inertia(rng)
    counts = []
    for _ in range(200):
        # typical quadrotor rates: up to ~6 rad/s about any axis
        Omega = rng.normal(size=3) * rng.uniform(0.05, 3.5)
        h = rng.choice([0.002, 0.005, 0.01, 0.02])
        F, it = solve_F_implicit(J, Omega, h)
        counts.append(it)
        assert np.max(np.abs(F.T @ F - np.eye(3))) < 1e-15
        assert np.linalg.det(F) == pytest.approx(1.0, abs=1e-15)
        assert lgvi_residual(J, Omega, h, F) < 1e-14
        assert it <= 5
        # the explicit F of the paper is a first-order approximation of it, not equal
        Fe = solve_F_explicit(Omega, h)
        dist = np.linalg.norm(log_so3(F.T @ Fe))
        assert dist < 0.5 * (h * np.linalg.norm(Omega)) ** 2
    assert max(counts) <= 3  # quadratic convergence from f = hΩ/2


def test_implicit_F_residual_far_below_tolerance_and_iterations_reported():
    F, it = solve_F_implicit(J_PAPER, OMEGA0, 0.01)
    assert it == 2
    assert lgvi_residual(J_PAPER, OMEGA0, 0.01, F) < 1e-17
    F0, it0 = solve_F_implicit(J_PAPER, np.zeros(3), 0.01)
    assert it0 == 0 and np.array_equal(F0, np.eye(3))


def test_newton_failure_raises_with_residual():
    with pytest.raises(RuntimeError, match='residual'):
        solve_F_implicit(J_PAPER, OMEGA0, 0.01, max_iter=1)
    lg = LGVI(MASS, J_PAPER, 0.01, newton_max_iter=1)
    s = _state(Omega=OMEGA0)
    with pytest.raises(RuntimeError, match='residual'):
        lg.step(s, 0.0, np.zeros(3))


def test_explicit_F_is_the_exponential_of_h_Omega():
    rng = np.random.default_rng(3)
    for _ in range(20):
        Omega = rng.normal(size=3) * 3.0
        assert np.allclose(solve_F_explicit(Omega, 0.01),
                           Rotation.from_rotvec(0.01 * Omega).as_matrix(), atol=1e-15)
    assert np.allclose(solve_F_explicit([1e-9, 0.0, 0.0], 1.0),
                       Rotation.from_rotvec([1e-9, 0, 0]).as_matrix(), atol=1e-18)


# --------------------------------------------------------------------------------------
# Torque-free rigid body
# --------------------------------------------------------------------------------------

@pytest.mark.slow   # long integrations
@pytest.mark.parametrize('method', ['implicit', 'explicit'])
def test_R_stays_orthogonal_over_1e5_steps(method):
    # a fast tumble (|Ω| ≈ 4.7 rad/s); NOTES.md item 10: both F keep R on SO(3)
    lg = LGVI(MASS, J_PAPER, 0.01, g=0.0, method=method)
    s = _state(Omega=np.array([1.3, -4.0, 2.1]))
    tau = np.zeros(3)
    step = lg.step
    for _ in range(100_000):
        s = step(s, 0.0, tau)
    assert np.max(np.abs(s.R.T @ s.R - np.eye(3))) < 1e-12
    assert np.linalg.det(s.R) == pytest.approx(1.0, abs=1e-12)
    assert s.t == pytest.approx(1000.0, abs=1e-9)


def test_implicit_energy_bounded_without_secular_drift(free_body_100s):
    e = free_body_100s['implicit']['energy_err']
    assert e.max() <= 1e-10
    first, last = e[:1000].max(), e[-1000:].max()
    # round-off only: the last 10 s are no worse than the first 10 s beyond a few ulps
    # (an absolute 1e-14 Newton tolerance gives 5e-12 → 4.5e-11 here, a drift this catches)
    assert last <= 3.0 * first + 1e-13


def test_spatial_angular_momentum_conserved_by_both_F(free_body_100s):
    for method in ('implicit', 'explicit'):
        assert free_body_100s[method]['momentum_err'].max() < 1e-12, method


def test_explicit_F_drifts_in_energy_by_percent(free_body_100s):
    e_imp = free_body_100s['implicit']['energy_err'].max()
    e_exp = free_body_100s['explicit']['energy_err']
    assert e_exp.max() > 100.0 * e_imp
    assert 0.005 < e_exp.max() < 0.05  # NOTES.md item 10: ~1.6 %
    assert e_exp[-1000:].max() > 10.0 * e_exp[:1000].max()  # secular, not oscillatory


def test_newton_iterations_along_the_free_body_run(free_body_100s):
    it = free_body_100s['implicit']['iters']
    assert it.max() <= 5 and it.min() >= 1
    assert np.all(free_body_100s['explicit']['iters'] == 0)


def test_attitude_second_order_against_solve_ivp():
    T = 5.0
    sol = solve_ivp(_free_body_rhs(J_PAPER), (0.0, T),
                    np.concatenate([np.eye(3).ravel(), OMEGA0]),
                    method='DOP853', rtol=1e-12, atol=1e-12)
    R_ref = sol.y[:9, -1].reshape(3, 3)
    W_ref = sol.y[9:, -1]
    err = {}
    for h in (0.01, 0.005):
        s = _run_free_body('implicit', T=T, h=h)['state']
        err[h] = (np.linalg.norm(log_so3(R_ref.T @ s.R)), np.max(np.abs(s.Omega - W_ref)))
    assert err[0.01][0] < 2e-3 and err[0.01][1] < 2e-4
    for i in (0, 1):
        assert 3.5 < err[0.01][i] / err[0.005][i] < 4.5  # O(h²)
    s_exp = _run_free_body('explicit', T=T, h=0.01)['state']
    assert np.linalg.norm(log_so3(R_ref.T @ s_exp.R)) > 5.0 * err[0.01][0]


def test_after_100s_explicit_is_far_from_the_true_attitude(free_body_100s):
    sol = solve_ivp(_free_body_rhs(J_PAPER), (0.0, 100.0),
                    np.concatenate([np.eye(3).ravel(), OMEGA0]),
                    method='DOP853', rtol=1e-12, atol=1e-12)
    R_ref = sol.y[:9, -1].reshape(3, 3)
    ang = {m: np.linalg.norm(log_so3(R_ref.T @ free_body_100s[m]['state'].R))
           for m in ('implicit', 'explicit')}
    assert ang['implicit'] < 0.05
    assert ang['explicit'] > math.radians(100.0)


def test_full_inertia_conserves_energy_and_momentum():
    J = _full_inertia(np.random.default_rng(4))
    r = _run_free_body('implicit', T=20.0, J=J, Omega0=np.array([0.5, -1.5, 2.5]))
    assert r['energy_err'].max() < 1e-12
    assert r['momentum_err'].max() < 1e-12


# --------------------------------------------------------------------------------------
# Translational part and external inputs
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize('h', [0.01, 0.005])
def test_free_fall_from_rest(h):
    lg = LGVI(MASS, J_PAPER, h, g=G)
    s = _state()
    n = int(round(1.0 / h))
    for _ in range(n):
        s = lg.step(s, 0.0, np.zeros(3))
    t = s.t
    assert t == pytest.approx(1.0, abs=1e-12)
    assert np.allclose(s.v, G * t * E3, atol=1e-12)
    # b_{k+1} = b_k + h v_k is exact for the discrete sequence: b_N = g h² N(N−1)/2,
    # i.e. ½ g t² − ½ g h t: first order in h
    assert s.b[2] == pytest.approx(0.5 * G * t * t - 0.5 * G * h * t, abs=1e-12)
    assert abs(s.b[2] - 0.5 * G * t * t) <= 0.5 * G * h * t + 1e-12
    assert np.allclose(s.b[:2], 0.0, atol=0.0)


def test_hover_keeps_position():
    lg = LGVI(MASS, J_PAPER, 0.01, g=G)
    b0 = np.array([1.0, -2.0, -10.0])
    s = _state(b=b0)
    for _ in range(1000):
        s = lg.step(s, MASS * G, np.zeros(3))
    assert np.max(np.abs(s.b - b0)) < 1e-12
    assert np.max(np.abs(s.v)) < 1e-12
    assert np.array_equal(s.R, np.eye(3))


def test_thrust_acts_along_minus_b3():
    h = 0.01
    lg = LGVI(MASS, J_PAPER, h, g=G)
    ang = math.radians(20.0)
    f = MASS * G / math.cos(ang)  # vertical component balances gravity
    # roll right by φ (FRD: right wing down): −b3 tilts toward +east
    s1 = lg.step(_state(R=Rotation.from_rotvec([ang, 0.0, 0.0]).as_matrix()), f, np.zeros(3))
    assert s1.v[0] == pytest.approx(0.0, abs=1e-15)
    assert s1.v[1] == pytest.approx(h * G * math.tan(ang), rel=1e-12)
    assert s1.v[2] == pytest.approx(0.0, abs=1e-14)
    # pitch nose up by θ: −b3 tilts backward, toward −north
    s2 = lg.step(_state(R=Rotation.from_rotvec([0.0, ang, 0.0]).as_matrix()), f, np.zeros(3))
    assert s2.v[0] == pytest.approx(-h * G * math.tan(ang), rel=1e-12)
    assert s2.v[1] == pytest.approx(0.0, abs=1e-15)
    assert s2.v[2] == pytest.approx(0.0, abs=1e-14)
    # the thrust direction is that of R_{k+1}: with a body rate the step uses the rotated b3
    s3 = lg.step(_state(Omega=[0.0, 5.0, 0.0]), MASS * G, np.zeros(3))
    assert np.allclose(s3.v, h * G * E3 - h * G * s3.R @ E3, atol=1e-15)
    assert s3.v[0] < 0.0


def test_constant_external_force_is_inertial():
    # gravity cancelled and a 2 N push north, while the vehicle tumbles: the inertial
    # force must produce the same motion whatever R does
    h, n = 0.01, 300
    force = np.array([2.0, 0.0, -MASS * G])
    lg = LGVI(MASS, J_PAPER, h, g=G)
    s = _state(R=Rotation.from_rotvec([0.3, -0.4, 1.0]).as_matrix(), Omega=[1.0, -2.0, 0.5])
    for _ in range(n):
        s = lg.step(s, 0.0, np.zeros(3), force_ext_ned=force)
    a = 2.0 / MASS
    assert s.v[0] == pytest.approx(a * n * h, rel=1e-12)
    assert s.b[0] == pytest.approx(a * h * h * n * (n - 1) / 2, rel=1e-12)
    assert np.max(np.abs(s.v[1:])) < 1e-12 and np.max(np.abs(s.b[1:])) < 1e-12


def test_external_torque_adds_to_control_torque():
    lg = LGVI(MASS, J_PAPER, 0.01, g=G)
    s = _state()
    tq = np.array([0.05, 0.0, 0.0])
    for _ in range(100):
        s = lg.step(s, 0.0, np.zeros(3), torque_ext_frd=tq)
    # about a principal axis from rest: J_xx Ω_x grows by h τ per step, Ω stays on the axis
    assert s.Omega[0] == pytest.approx(100 * 0.01 * 0.05 / 0.0820, rel=1e-12)
    assert np.max(np.abs(s.Omega[1:])) < 1e-15
    rng = np.random.default_rng(5)
    s0 = _state(R=Rotation.random(random_state=rng).as_matrix(), Omega=rng.normal(size=3))
    t1, t2 = rng.normal(size=3), rng.normal(size=3)
    a = lg.step(s0, 30.0, t1, torque_ext_frd=t2)
    b = lg.step(s0, 30.0, t1 + t2)
    assert np.allclose(a.Omega, b.Omega, atol=1e-15, rtol=0)


@pytest.mark.parametrize('method', ['implicit', 'explicit'])
def test_step_matches_eq45_in_body_velocity_form(method):
    """The inertial-velocity evaluation equals eq. (45) as printed, row by row."""
    rng = np.random.default_rng(6)
    J = _full_inertia(rng)
    h = 0.01
    lg = LGVI(MASS, J, h, g=G, method=method)
    for _ in range(50):
        R = Rotation.random(random_state=rng).as_matrix()
        s = _state(R=R, b=rng.normal(size=3), v=rng.normal(size=3) * 3,
                   Omega=rng.normal(size=3) * 2, t=rng.uniform(0, 10))
        f = rng.uniform(0.0, 80.0)
        tau = rng.normal(size=3)
        fe = rng.normal(size=3) * 5
        out = lg.step(s, f, tau, force_ext_ned=fe)
        F = (solve_F_implicit(J, s.Omega, h)[0] if method == 'implicit'
             else solve_F_explicit(s.Omega, h))
        nu = R.T @ s.v
        R1 = R @ F
        b1 = h * R @ nu + s.b
        nu1 = (MASS * F.T @ nu + h * MASS * G * R1.T @ E3 - h * f * E3 + h * R1.T @ fe) / MASS
        W1 = np.linalg.solve(J, F.T @ J @ s.Omega + h * tau)
        assert np.allclose(out.R, R1, atol=1e-14, rtol=0)
        assert np.allclose(out.b, b1, atol=1e-13, rtol=0)
        assert np.allclose(out.v, R1 @ nu1, atol=1e-13, rtol=0)
        assert np.allclose(out.nu, nu1, atol=1e-13, rtol=0)
        assert np.allclose(out.Omega, W1, atol=1e-13, rtol=0)
        assert out.t == s.t + h


# --------------------------------------------------------------------------------------
# Batch kernel (structure of arrays, the fleet's): LGVI.step_batch
# --------------------------------------------------------------------------------------

def _soa_step(lg, R, b, v, W, f, tau, fe=None, te=None):
    """LGVI.step_batch on (N, ...) inputs: (R, b, v, W) (N, ...) and the failed mask."""
    n = len(f)
    ws = Scratch(n)
    out = (np.empty((3, 3, n)), np.empty((3, n)), np.empty((3, n)), np.empty((3, n)))
    failed = lg.step_batch(np.ascontiguousarray(np.transpose(R, (1, 2, 0))),
                           np.ascontiguousarray(b.T), np.ascontiguousarray(v.T),
                           np.ascontiguousarray(W.T), np.asarray(f, float),
                           np.ascontiguousarray(tau.T), ws, out,
                           force_ext_ned=None if fe is None else np.ascontiguousarray(fe.T),
                           torque_ext_frd=None if te is None else np.ascontiguousarray(te.T))
    Rn, bn, vn, Wn = out
    return np.transpose(Rn, (2, 0, 1)), bn.T, vn.T, Wn.T, failed


@pytest.mark.parametrize('method, J_kind', [('implicit', 'paper'), ('explicit', 'paper'),
                                            ('explicit', 'full')])
def test_batch_equals_single_step(method, J_kind):
    """Every vehicle of the SoA kernel equals LGVI.step to round-off: the same operations,
    summed in another order in places (einsum's R X, gravity after the thrust term), so a
    few ulp of the largest term (|b| ~ 30 m, |v| ~ 10 m/s, |Ω| ≤ 10 rad/s) — 1e-12 leaves
    a factor > 10 over that."""
    rng = np.random.default_rng(7)
    J = J_PAPER if J_kind == 'paper' else _full_inertia(rng)
    lg = LGVI(MASS, J, 0.01, g=G, method=method)
    N = 64
    R = Rotation.random(N, random_state=rng).as_matrix()
    b = rng.normal(size=(N, 3)) * 10
    v = rng.normal(size=(N, 3)) * 3
    W = rng.normal(size=(N, 3)) * rng.uniform(0.0, 4.0, size=(N, 1))
    W[0] = 0.0  # converged at the first guess
    f = rng.uniform(0.0, 80.0, size=N)
    tau = rng.normal(size=(N, 3))
    fe = rng.normal(size=(N, 3))
    te = rng.normal(size=(N, 3)) * 0.1
    Rb, bb, vb, Wb, failed = _soa_step(lg, R, b, v, W, f, tau, fe, te)
    assert not failed.any()
    it_batch = lg.last_newton_iterations
    its = []
    for i in range(N):
        s = lg.step(_state(R[i], b[i], v[i], W[i]), f[i], tau[i], force_ext_ned=fe[i],
                    torque_ext_frd=te[i])
        its.append(lg.last_newton_iterations)
        for got, want in ((Rb[i], s.R), (bb[i], s.b), (vb[i], s.v), (Wb[i], s.Omega)):
            assert np.max(np.abs(got - want)) < 1e-12
    assert it_batch == max(its)
    assert np.max(np.abs(np.einsum('nji,njk->nik', Rb, Rb) - np.eye(3))) < 1e-14


def test_batch_implicit_solve_needs_a_diagonal_inertia():
    """Every scenario's J is diagonal (vehicle.inertia_diag); a full J is the scalar step's."""
    lg = LGVI(MASS, _full_inertia(np.random.default_rng(1)), 0.01)
    z = np.zeros((2, 3))
    with pytest.raises(ValueError, match='diagonal J'):
        _soa_step(lg, np.repeat(np.eye(3)[None], 2, axis=0), z, z, z, np.ones(2), z)


def test_batch_marks_the_vehicles_whose_solve_fails():
    """A vehicle the Newton iteration cannot converge for within newton_max_iter (a fast
    spin with one update allowed), or a non-finite one, is flagged; the rest are exact."""
    lg = LGVI(MASS, J_PAPER, 0.01, newton_max_iter=1)
    N = 4
    R = np.repeat(np.eye(3)[None], N, axis=0)
    z = np.zeros((N, 3))
    W = z.copy()
    W[1] = [30.0, -20.0, 10.0]     # needs several updates
    W[3] = [np.nan, 0.0, 0.0]
    _, bn, _, Wn, failed = _soa_step(lg, R, z, z, W, np.full(N, 10.0), z)
    assert failed.tolist() == [False, True, False, True]
    one = LGVI(MASS, J_PAPER, 0.01)
    s = one.step(_state(), 10.0, np.zeros(3))
    assert np.max(np.abs(Wn[0] - s.Omega)) < 1e-15 and np.max(np.abs(bn[2] - s.b)) < 1e-15


# --------------------------------------------------------------------------------------
# Input validation
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize('kwargs, field', [
    (dict(mass=-1.0), 'mass'),
    (dict(mass=0.0), 'mass'),
    (dict(mass=float('nan')), 'mass'),
    (dict(J=np.diag([0.1, 0.1, -0.1])), 'J'),
    (dict(J=np.array([[0.1, 0.05, 0], [0.0, 0.1, 0], [0, 0, 0.1]])), 'J'),  # not symmetric
    (dict(J=np.diag([0.1, np.inf, 0.1])), 'J'),
    (dict(J=np.eye(2)), 'J'),
    (dict(h=0.0), 'h'),
    (dict(h=-0.01), 'h'),
    (dict(h=float('inf')), 'h'),
    (dict(method='rk4'), 'method'),
    (dict(g=float('nan')), 'g'),
    (dict(newton_tol=0.0), 'newton_tol'),
    (dict(newton_max_iter=0), 'newton_max_iter'),
])
def test_constructor_rejects_bad_parameters(kwargs, field):
    args = dict(mass=MASS, J=J_PAPER, h=0.01)
    args.update(kwargs)
    with pytest.raises(ValueError, match=rf'^{field}\b'):
        LGVI(**args)


def test_step_rejects_non_finite_inputs_by_name():
    lg = LGVI(MASS, J_PAPER, 0.01)
    s = _state(Omega=OMEGA0)
    with pytest.raises(ValueError, match=r'^f must be finite'):
        lg.step(s, float('nan'), np.zeros(3))
    with pytest.raises(ValueError, match=r'^tau must be finite'):
        lg.step(s, 10.0, np.array([0.0, np.inf, 0.0]))
    with pytest.raises(ValueError, match=r'^tau must have shape'):
        lg.step(s, 10.0, np.zeros(2))
    with pytest.raises(ValueError, match=r'^force_ext_ned must be finite'):
        lg.step(s, 10.0, np.zeros(3), force_ext_ned=[0.0, float('nan'), 0.0])
    with pytest.raises(ValueError, match=r'^torque_ext_frd must be finite'):
        lg.step(s, 10.0, np.zeros(3), torque_ext_frd=[float('-inf'), 0.0, 0.0])
    with pytest.raises(ValueError, match=r'state\.Omega'):
        lg.step(_state(Omega=[np.nan, 0.0, 0.0]), 10.0, np.zeros(3))
    with pytest.raises(ValueError, match=r'state\.v'):
        lg.step(_state(v=[0.0, np.inf, 0.0]), 10.0, np.zeros(3))


def test_energy_helper():
    J = _full_inertia(np.random.default_rng(8))
    w = np.array([0.4, -1.0, 2.0])
    assert rigid_body_energy(J, w) == pytest.approx(0.5 * w @ J @ w, rel=1e-15)
    R = Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix()
    assert np.allclose(spatial_angular_momentum(R, J, w), R @ J @ w, atol=1e-16)


@pytest.mark.slow   # long integrations
def test_batch_long_run_keeps_invariants():
    """1e4 batch steps of 4 torque-free bodies: SO(3), energy and momentum, no drift."""
    rng = np.random.default_rng(9)
    lg = LGVI(MASS, J_PAPER, 0.01, g=0.0)
    N = 4
    R = Rotation.random(N, random_state=rng).as_matrix()
    W = np.vstack([OMEGA0, rng.normal(size=(N - 1, 3)) * 2.0])
    E0 = 0.5 * np.einsum('ni,ij,nj->n', W, J_PAPER, W)
    pi0 = np.einsum('nij,jk,nk->ni', R, J_PAPER, W)
    ws = Scratch(N)
    state = [np.ascontiguousarray(np.transpose(R, (1, 2, 0))), np.zeros((3, N)),
             np.zeros((3, N)), np.ascontiguousarray(W.T)]
    spare = [np.empty_like(x) for x in state]
    f, tau = np.zeros(N), np.zeros((3, N))
    for _ in range(10_000):
        assert not lg.step_batch(*state, f, tau, ws, spare).any()
        state, spare = spare, state
    R, W = np.transpose(state[0], (2, 0, 1)), state[3].T
    E = 0.5 * np.einsum('ni,ij,nj->n', W, J_PAPER, W)
    pi = np.einsum('nij,jk,nk->ni', R, J_PAPER, W)
    assert np.max(np.abs(E / E0 - 1.0)) < 1e-12
    assert np.max(np.abs(pi - pi0)) / np.max(np.abs(pi0)) < 1e-12
    assert np.max(np.abs(np.einsum('nji,njk->nik', R, R) - np.eye(3))) < 1e-12
