"""The position / desired-attitude law, eq. (17)–(25) (core/laws/position.py), in its three
forms.

Physics checked (on the reference form):

* eq. (17)–(19): the control force, its sign on a_d (eq. 14's typo, NOTES.md item 2), the
  thrust projection and its clamps, the thrust direction;
* R_d of eq. (20)–(21) is a proper rotation with R_d e3 = r3d and no NaN, for every s_d
  method (prop1, prop2, heading), on a 20k-point Fibonacci sphere and at the directions
  where the primary s_d is parallel to r3d (NOTES.md items 4–5; the exact Prop. 1 zeros
  are found by root-finding), and the selected transverse vector is never near-parallel;
* Prop. 1's claim holds below 90° of tilt (|r3d × s_d| ≥ 0.68 for μ = 4, NOTES item 4);
* the hysteresis switch: one switch per excursion while r3d oscillates about the
  threshold, against chatter at every crossing without hysteresis;
* analytic Ω_d, Ω̇_d agree with central differences of R_d(t) along a closed-loop
  trajectory, and the finite-difference mode is eq. (45) literally (log map / h, warm
  start), lagging the analytic Ω_d by h/2.

The fast scalar form (:class:`FastPositionController`) and the batch kernel
(:class:`BatchPositionLaw`) equal the reference over random states and references for
every s_d and Ω_d option, clamps and hysteresis bands — to within first-order round-off
bounds derived for each case (test/roundoff.py: the law's divisors ‖φ̄_c‖ and ‖r3d × s_d‖
and the sizes of its terms set them), with the same s_d branches and switch counts; and
both raise the reference's errors.
"""
import math
from dataclasses import replace as _replace
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

import roundoff
from quad_geometric_control.core.closed_loop import run_closed_loop
from quad_geometric_control.core.laws.position import (
    A2, A2B, OMEGA_D_METHODS, S_D_METHODS, BatchPositionLaw, FastPositionController,
    PositionController, PositionGains, control_force, thrust_magnitude, transverse_vector)
from quad_geometric_control.core.params import (
    read_param_file, scenario_from_flat, validated_groups)
from quad_geometric_control.core.so3 import exp_so3, matrix_from_quat_wxyz
from quad_geometric_control.core.types import AttitudeTarget, FlatOutput, RigidBodyState

CONFIG = Path(__file__).resolve().parents[1] / 'config'
M, G = 4.34, 9.81
# D = 0: eq. (17) as printed; D = M s⁻¹: PX4 SIH's drag on our model mass (the drag
# feed-forward, core/laws/position.py step 1)
DRAGS = (0.0, M)
E1, E2, E3 = np.eye(3)
ONES = np.ones(3)


def _fibonacci_sphere(n):
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    th = math.pi * (1.0 + math.sqrt(5.0)) * i
    return np.column_stack([r * np.cos(th), r * np.sin(th), z])


def _hover_state(R=None, t=0.0):
    z = np.zeros(3)
    return RigidBodyState(R=np.eye(3) if R is None else R, b=z, v=z, Omega=z, t=t)


def _ref_for_direction(r3d, t=0.0, yaw=0.3):
    """A reference whose φ̄_c (zero tracking error) is m g r3d: a_d = g e3 − g r3d."""
    return FlatOutput(t=t, b=np.zeros(3), v=np.zeros(3), a=G * E3 - G * np.asarray(r3d),
                      yaw=yaw)


def _primary_norm(method, r3d, mu=4.0, yaw=0.3):
    s, _, _ = transverse_vector(method, 0, r3d, np.zeros(3), np.zeros(3), mu, yaw, 0.0, 0.0)
    return float(np.linalg.norm(np.cross(r3d, s)))


def _prop1_zeros(mu=4.0):
    """The exact zeros of r3d × (𝟙 × r3d + μ e1) on the sphere, by root-finding from
    NOTES.md item 4's approximate points."""
    def res(x):
        r = x / np.linalg.norm(x)
        return np.cross(r, np.cross(ONES, r) + mu * E1)
    zeros = []
    for x0 in ([0.940, 0.296, -0.171], [-0.940, 0.171, -0.296]):
        sol = least_squares(res, x0, xtol=1e-15, ftol=1e-15, gtol=1e-15)
        zeros.append(sol.x / np.linalg.norm(sol.x))
    return zeros


PROP2_ZERO = np.array([1.0, -1.0, 1.0]) / math.sqrt(3.0)
# NOTES.md items 4-5 as printed (the ± pairs), plus the Prop. 2 zeros
NOTES_DIRECTIONS = [np.array(v) / np.linalg.norm(v) for v in (
    [0.940, 0.171, -0.296], [-0.940, -0.171, 0.296], [0.940, 0.296, -0.171],
    [-0.940, -0.296, 0.171], [-0.940, 0.171, -0.296])] + [PROP2_ZERO, -PROP2_ZERO]


def _check_Rd(R_d, r3d, tol=1e-12):
    assert np.all(np.isfinite(R_d))
    assert np.max(np.abs(R_d.T @ R_d - np.eye(3))) < tol
    assert np.linalg.det(R_d) == pytest.approx(1.0, abs=tol)
    np.testing.assert_allclose(R_d @ E3, r3d, rtol=0, atol=tol)


# ------------------------------------------------------------------ eq. (17)–(19)
def test_control_force_eq17_and_thrust_eq18():
    P, Lv = np.diag([38.0, 30.0, 20.0]), np.diag([25.0, 20.0, 15.0])
    bt, vt, ad = np.array([0.1, -0.2, 0.3]), np.array([0.5, 0.1, -0.4]), np.array([1.0, 2.0, -3.0])
    phi = control_force(M, G, P, Lv, bt, vt, ad)
    # hand-computed: m g e3 + P b̃ + L_v ṽ − m a_d
    np.testing.assert_allclose(phi, [3.8 + 12.5 - 4.34, -6.0 + 2.0 - 8.68,
                                     M * G + 6.0 - 6.0 + 13.02], rtol=1e-14)
    # hover: φ̄_c = m g e3 down (NED), thrust m g
    phi0 = control_force(M, G, P, Lv, np.zeros(3), np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(phi0, [0.0, 0.0, M * G])
    assert thrust_magnitude(phi0, np.eye(3), 0.0, math.inf) == pytest.approx(M * G)
    # a vehicle below its target (b̃_z > 0 in NED) is pushed up: more thrust
    assert control_force(M, G, P, Lv, np.array([0, 0, 0.1]), np.zeros(3), np.zeros(3))[2] > M * G
    # f = (R e3)·φ̄_c: tilted 60° the projection halves; the clamps apply
    R60 = Rotation.from_rotvec([math.radians(60.0), 0.0, 0.0]).as_matrix()
    assert thrust_magnitude(phi0, R60, 0.0, math.inf) == pytest.approx(0.5 * M * G)
    assert thrust_magnitude(phi0, R60, 30.0, math.inf) == 30.0
    assert thrust_magnitude(phi0, np.eye(3), 0.0, 40.0) == 40.0
    upside_down = np.diag([1.0, -1.0, -1.0])
    assert thrust_magnitude(phi0, upside_down, 1.0, 100.0) == 1.0  # never negative


def test_update_points_R_d_along_phi_and_scales_back_to_f_max():
    pc = PositionController(M, G, PositionGains(f_max=50.0), 0.01)
    ref = FlatOutput(t=0.0, b=np.zeros(3), v=np.zeros(3), a=np.array([-30.0, 0.0, -20.0]))
    tg = pc.update(_hover_state(), ref)
    raw = M * G * E3 - M * ref.a
    assert np.linalg.norm(raw) > 50.0
    np.testing.assert_allclose(tg.phi_c, 50.0 * raw / np.linalg.norm(raw), rtol=1e-14)
    _check_Rd(tg.R_d, raw / np.linalg.norm(raw))
    assert tg.f <= 50.0


def test_zero_force_keeps_hover_direction_without_nan():
    """φ̄_c = 0 (free fall demanded): r3d is undefined (eq. 19); the stage keeps e3."""
    for method in ('analytic', 'finite_difference'):
        pc = PositionController(M, G, PositionGains(omega_d_method=method), 0.01)
        ref = FlatOutput(t=0.0, b=np.zeros(3), v=np.zeros(3), a=G * E3)
        tg = pc.update(_hover_state(), ref)
        _check_Rd(tg.R_d, E3)
        assert np.all(np.isfinite(tg.Omega_d)) and np.all(np.isfinite(tg.dOmega_d))


# ------------------------------------------------------------------ R_d on the sphere
@pytest.fixture(scope='module')
def sphere():
    return _fibonacci_sphere(20000)


def _s_d_batch(method, branch, r3, mu=4.0, yaw=0.3):
    """Eq. (22), eq. (25) and the heading b1d, restated for (N, 3) arrays, per branch."""
    if method == 'prop1':
        e = np.where(branch[:, None] == 0, E1, E2)
        return np.cross(ONES, r3) + mu * e
    if method == 'prop2':
        return np.where(branch[:, None] == 0, r3 @ A2.T, r3 @ A2B.T)
    psi = yaw + 0.5 * math.pi * branch
    return np.column_stack([np.cos(psi), np.sin(psi), np.zeros_like(psi)])


@pytest.mark.slow   # a dense sphere of thrust directions
@pytest.mark.parametrize('method', ['prop1', 'prop2', 'heading'])
def test_R_d_proper_rotation_on_dense_sphere(sphere, method):
    """One controller walks the whole sphere (its branch state carries over, so every
    point is met in whichever branch the previous one left)."""
    gains = PositionGains(s_d_method=method, omega_d_method='finite_difference')
    pc = PositionController(M, G, gains, 0.01)
    st = _hover_state()
    out = [pc.update(st, _ref_for_direction(r3d)) for r3d in sphere]
    R = np.array([tg.R_d for tg in out])
    branch = np.array([tg.s_d_branch for tg in out])
    assert np.all(np.isfinite(R)) and all(np.all(np.isfinite(tg.Omega_d)) for tg in out)
    assert np.max(np.abs(np.transpose(R, (0, 2, 1)) @ R - np.eye(3))) < 1e-12
    assert np.max(np.abs(np.linalg.det(R) - 1.0)) < 1e-12
    assert np.max(np.abs(R[:, :, 2] - sphere)) < 1e-12
    # R_d is eq. (20)-(21) with the branch's s_d: r2d ∥ r3d × s_d
    c = np.cross(sphere, _s_d_batch(method, branch, sphere))
    sel = np.linalg.norm(c, axis=1)
    np.testing.assert_allclose(R[:, :, 1], c / sel[:, None], atol=1e-12)
    # the transverse vector in use is never close to parallel to r3d
    assert sel.min() > 0.15, sel.min()
    assert pc.switches > 0 and 0 < branch.sum() < 0.05 * len(branch)


@pytest.mark.parametrize('method', ['prop1', 'prop2', 'heading'])
@pytest.mark.parametrize('omega_d', ['analytic', 'finite_difference'])
def test_R_d_at_the_bad_directions(method, omega_d):
    zeros = _prop1_zeros()
    for z in zeros:  # NOTES.md item 4: Prop. 1 really has exact zeros (claim is false)
        assert _primary_norm('prop1', z) < 1e-14
        assert z[2] < 0.0          # beyond horizontal: tilt > 90° from hover (r3d = e3)
    assert _primary_norm('prop2', PROP2_ZERO) < 1e-15
    assert math.degrees(math.acos(PROP2_ZERO @ E3)) == pytest.approx(54.7356, abs=1e-3)
    heading_zero = np.array([math.cos(0.3), math.sin(0.3), 0.0])   # r3d = b1d
    assert _primary_norm('heading', heading_zero) < 1e-15
    rng = np.random.default_rng(4)
    directions = NOTES_DIRECTIONS + zeros + [-z for z in zeros] + [heading_zero, -heading_zero]
    for d in directions:
        for r3d in [d] + [d + 1e-6 * rng.normal(size=3) for _ in range(3)]:
            r3d = r3d / np.linalg.norm(r3d)
            pc = PositionController(M, G, PositionGains(s_d_method=method, omega_d_method=omega_d),
                                    0.01)
            tg = pc.update(_hover_state(), _ref_for_direction(r3d))
            _check_Rd(tg.R_d, r3d)
            assert np.all(np.isfinite(tg.Omega_d)) and np.all(np.isfinite(tg.dOmega_d))
            if _primary_norm(method, r3d) < 0.2:
                assert tg.s_d_branch == 1   # the fallback took over


def test_prop1_safe_below_90_degrees_of_tilt(sphere):
    """NOTES.md item 4: for μ = 4, |r3d × s_d| ≥ 0.68 below 90° of tilt, ≥ 2.7 below 60°
    (checked on the core's transverse_vector at a sample, on the batch form everywhere)."""
    zero = np.zeros(len(sphere), dtype=int)
    n1 = np.linalg.norm(np.cross(sphere, _s_d_batch('prop1', zero, sphere)), axis=1)
    for r in sphere[::997]:
        assert _primary_norm('prop1', r) == pytest.approx(
            np.linalg.norm(np.cross(r, _s_d_batch('prop1', np.zeros(1, int), r[None])[0])))
    assert n1[sphere[:, 2] >= 0.0].min() >= 0.68
    assert n1[sphere[:, 2] >= 0.5].min() >= 2.7
    assert n1.min() < 0.05                      # and it does vanish beyond horizontal
    # while Prop. 2's zero sits at 54.7° of tilt, inside ordinary manoeuvres (item 5)
    n2 = np.linalg.norm(np.cross(sphere, _s_d_batch('prop2', zero, sphere)), axis=1)
    assert n2[sphere[:, 2] >= 0.5].min() < 0.05


# ------------------------------------------------------------------ hysteresis
def _path_to_prop2_zero(lam):
    r = (1.0 - lam) * E3 + lam * PROP2_ZERO
    return r / np.linalg.norm(r)


def _lam_at(norm_value):
    """λ along e3 → Prop. 2's zero where |A2 r3d| = norm_value (bisection; monotone)."""
    lo, hi = 0.0, 1.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if np.linalg.norm(A2 @ _path_to_prop2_zero(mid)) > norm_value:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@pytest.mark.parametrize('return_threshold, expect_switches', [(0.4, 2), (0.2 + 1e-9, None)])
def test_hysteresis_switches_once_per_excursion(return_threshold, expect_switches):
    """r3d oscillates (40 periods) about the switching threshold |A2 r3d| = 0.2 between
    0.15 and 0.3, then returns to hover. With hysteresis (return at 0.4): one switch in,
    one switch out. Without (return ≈ switch): a switch at nearly every crossing."""
    gains = PositionGains(s_d_method='prop2', s_d_switch=0.2, s_d_return=return_threshold)
    pc = PositionController(M, G, gains, 0.01)
    lam_hi, lam_lo = _lam_at(0.15), _lam_at(0.3)
    ts = np.arange(0.0, 8.0, 0.01)
    lam = np.where(ts < 0.5, ts / 0.5 * lam_lo, 0.5 * (lam_hi + lam_lo)
                   + 0.5 * (lam_hi - lam_lo) * np.sin(2 * math.pi * 5.0 * (ts - 0.5)))
    lam = np.where(ts > 7.5, lam_lo * (8.0 - ts) / 0.5, lam)   # back to hover
    branches, n0 = [], []
    for t, l in zip(ts, lam):
        r3d = _path_to_prop2_zero(l)
        tg = pc.update(_hover_state(t=t), _ref_for_direction(r3d, t=t))
        _check_Rd(tg.R_d, r3d)
        branches.append(tg.s_d_branch)
        n0.append(np.linalg.norm(A2 @ r3d))
    n0 = np.array(n0)
    crossings = int(np.sum(np.diff(np.sign(n0 - 0.2)) != 0))
    assert crossings >= 70                    # r3d really crosses the threshold often
    assert max(n0[(ts > 0.5) & (ts < 7.5)]) < 0.4
    if expect_switches is not None:
        assert pc.switches == expect_switches
        assert branches[-1] == 0 and max(branches) == 1
    else:
        assert pc.switches >= 0.9 * crossings


def test_fallbacks_are_transverse_where_primaries_vanish():
    """Each fallback is far from parallel at its primary's zero (the switch helps)."""
    for method, zero in (('prop2', PROP2_ZERO), ('prop1', _prop1_zeros()[0]),
                         ('prop1', _prop1_zeros()[1]),
                         ('heading', np.array([math.cos(0.3), math.sin(0.3), 0.0]))):
        s, _, _ = transverse_vector(method, 1, zero, np.zeros(3), np.zeros(3), 4.0, 0.3, 0, 0)
        assert np.linalg.norm(np.cross(zero, s)) > 0.9
    # Prop. 2's fallback A2b is orthogonal to r3d as well, and vanishes 70.5° away
    r = np.array([-1.0, 1.0, 1.0]) / math.sqrt(3.0)
    assert np.linalg.norm(A2B @ r) < 1e-15
    assert math.degrees(math.acos(abs(r @ PROP2_ZERO))) == pytest.approx(70.53, abs=0.01)


# --------------------------------------------------------- Ω_d, Ω̇_d along a closed loop
def _scenario(**groups):
    raw = read_param_file(CONFIG / 'paper_helix.yaml')
    for grp, vals in groups.items():
        raw.setdefault(grp, {}).update(vals)
    return scenario_from_flat(validated_groups(raw), name='test')


def _helix_run(h, T=1.0, drag=0.0):
    """The paper's helix with a heading s_d (smooth yaw demand), analytic Ω_d; ``drag``
    the vehicle's linear drag (plant and feed-forward), N·s/m."""
    sc = _scenario(shared={'h': h, 'vehicle.linear_drag': drag},
                   position_control={'s_d.method': 'heading', 'omega_d.method': 'analytic'},
                   simulator={'integrator': 'implicit', 'duration': T})
    log, _ = run_closed_loop(sc)
    return sc, log


@pytest.fixture(scope='module')
def smooth_run():
    return _helix_run(1e-3)


@pytest.mark.parametrize('drag', DRAGS)
def test_analytic_Omega_d_is_the_limit_of_finite_differences_of_R_d(smooth_run, drag):
    """Central differences of the sampled R_d(t_k) (and of Ω_d) differ from the analytic
    Ω_d (Ω̇_d) by 0.3 % of their size at h = 1 ms and by half that at 0.5 ms: first order
    in h, the one-step mismatch of the sampled plant (b_{k+1} = b_k + h v_k) against the
    continuous model the analytic derivatives differentiate. The limit is the analytic.
    With drag on (plant −D v, law −D v_d and the model's −(D/m) v) the same: a wrong drag
    term in φ̄̇_c or ȧ would leave an O(D/m) error that does not halve with h."""
    errs = []
    runs = ((smooth_run, _helix_run(5e-4)) if drag == 0.0
            else (_helix_run(1e-3, drag=drag), _helix_run(5e-4, drag=drag)))
    for sc, log in runs:
        h = sc.sim.h
        Rd, Wd, dWd, t = log['R_d'], log['Omega_d'], log['dOmega_d'], log['t']
        k = np.arange(int(0.2 / h), len(t) - 1)          # after the first transient
        rel = Rotation.from_matrix(np.transpose(Rd[k - 1], (0, 2, 1)) @ Rd[k + 1])
        Wd_fd = rel.as_rotvec() / (2 * h)                 # body-frame central difference
        dWd_fd = (Wd[k + 1] - Wd[k - 1]) / (2 * h)
        scale = np.max(np.linalg.norm(Wd[k], axis=1))
        dscale = np.max(np.linalg.norm(dWd[k], axis=1))
        assert scale > 1.0 and dscale > 1.0               # R_d really moves
        errs.append((np.max(np.linalg.norm(Wd_fd - Wd[k], axis=1)) / scale,
                     np.max(np.linalg.norm(dWd_fd - dWd[k], axis=1)) / dscale))
    (e1, d1), (e2, d2) = errs
    assert e1 < 5e-3 and d1 < 2e-2, errs
    assert e1 / e2 == pytest.approx(2.0, rel=0.15), errs
    assert d1 / d2 == pytest.approx(2.0, rel=0.25), errs


def test_finite_difference_mode_is_eq45_literally(smooth_run):
    """Fed the same states, the 'finite_difference' stage returns
    Ω_d,k = log(R_d,k−1ᵀR_d,k)^∨/h and Ω̇_d,k = (Ω_d,k − Ω_d,k−1)/h (warm start: zeros on
    the first sample, Ω̇_d = 0 on the second)."""
    sc, log = smooth_run
    h = sc.sim.h
    gains = PositionGains(P=sc.position.P, L_v=sc.position.L_v, f_min=sc.position.f_min,
                          f_max=sc.position.f_max, s_d_method='heading',
                          omega_d_method='finite_difference')
    pc = PositionController(sc.vehicle.mass, sc.vehicle.g, gains, h)
    n = 600
    Rd, Wd, dWd = [], [], []
    for k in range(n):
        st = RigidBodyState(R=log['R'][k], b=log['b'][k], v=log['v'][k],
                            Omega=log['Omega'][k], t=log['t'][k])
        ref = FlatOutput(t=log['t'][k], b=log['b_d'][k], v=log['v_d'][k], a=log['a_d'][k],
                         yaw=float(log['yaw_d'][k]))
        tg = pc.update(st, ref)
        Rd.append(tg.R_d)
        Wd.append(tg.Omega_d)
        dWd.append(tg.dOmega_d)
        # the same R_d as the closed loop's (fast form, analytic Ω_d: R_d does not depend
        # on the Ω_d method), to the round-off bound of this step
        bound = roundoff.position_law_bounds(sc.vehicle.mass, sc.vehicle.g, gains, st, ref,
                                             tg.s_d_branch)['R_d']
        assert np.max(np.abs(tg.R_d - log['R_d'][k])) <= roundoff.tol(bound), k
    Rd, Wd, dWd = np.array(Rd), np.array(Wd), np.array(dWd)
    assert np.all(Wd[0] == 0.0) and np.all(dWd[:2] == 0.0)
    # our log map against scipy's on the same matrices: each within 4κ(3 + 4)u of the
    # exact rotation vector (entries of size ≤ 1, κ ≈ 1 at these angles of ~1e-3 rad), /h
    lit = Rotation.from_matrix(np.transpose(Rd[:-1], (0, 2, 1)) @ Rd[1:]).as_rotvec() / h
    tol_log = roundoff.SAFETY * 2.0 * 4.0 * 7.0 * roundoff.U / h
    np.testing.assert_allclose(Wd[1:], lit, rtol=0, atol=tol_log)
    # Ω̇_d is this very expression on these very arrays: equal
    np.testing.assert_array_equal(dWd[2:], (Wd[2:] - Wd[1:-1]) / h)


def test_body_heading_keeps_the_vehicles_yaw():
    """s_d = 'body': R_d has the commanded thrust direction and the vehicle's own heading
    (r2d ⟂ R e1), so a level vehicle at any yaw gets R_d = R when φ̄_c is vertical."""
    rng = np.random.default_rng(11)
    pc = PositionController(4.34, 9.81, PositionGains(s_d_method='body'), 0.01)
    for _ in range(200):
        R = exp_so3(rng.normal(size=3) * 0.6)
        st = RigidBodyState(R=R, b=rng.normal(size=3), v=rng.normal(size=3),
                            Omega=rng.normal(size=3), t=0.0)
        ref = FlatOutput(t=0.0, b=np.zeros(3), v=np.zeros(3), a=rng.normal(size=3))
        pc.reset()
        tg = pc.update(st, ref)
        r3d = tg.phi_c / np.linalg.norm(tg.phi_c)
        np.testing.assert_allclose(tg.R_d[:, 2], r3d, atol=1e-12)
        assert abs(tg.R_d[:, 1] @ R[:, 0]) < 1e-12
        np.testing.assert_allclose(tg.R_d.T @ tg.R_d, np.eye(3), atol=1e-12)
    yaw = 1.1
    R = exp_so3([0.0, 0.0, yaw])
    st = RigidBodyState(R=R, b=np.zeros(3), v=np.zeros(3), Omega=np.zeros(3), t=0.0)
    pc.reset()
    tg = pc.update(st, FlatOutput(t=0.0, b=np.zeros(3), v=np.zeros(3), a=np.zeros(3)))
    np.testing.assert_allclose(tg.R_d, R, atol=1e-12)
    np.testing.assert_allclose(tg.Omega_d, 0.0, atol=1e-12)


def test_time_jump_backwards_resets_the_finite_differences():
    """A simulation reset (t jumps back) restarts the eq. (45) finite differences from
    the warm start instead of differencing across the jump (which would spike Ω_d, Ω̇_d)."""
    gains = PositionGains(s_d_method='heading', omega_d_method='finite_difference')
    for cls in (PositionController, FastPositionController):
        pc = cls(4.34, 9.81, gains, 0.01)
        ref = FlatOutput(t=0.0, b=np.zeros(3), v=np.zeros(3), a=np.zeros(3), yaw=0.0)
        for k in range(5):
            st = RigidBodyState(R=np.eye(3), b=np.array([0.01 * k, 0.0, 0.0]), v=np.zeros(3),
                                Omega=np.zeros(3), t=0.01 * k)
            out = pc.update(st, ref)
        assert np.linalg.norm(out.Omega_d) > 0.0  # the history is in use
        # reset: back to t = 0 with a very different state (a 1 m jump in position)
        st = RigidBodyState(R=exp_so3([0.3, 0.0, 0.0]), b=np.array([1.0, 1.0, 0.0]),
                            v=np.zeros(3), Omega=np.zeros(3), t=0.0)
        out = pc.update(st, ref)
        np.testing.assert_array_equal(out.Omega_d, 0.0)
        np.testing.assert_array_equal(out.dOmega_d, 0.0)
        st = RigidBodyState(R=st.R, b=st.b, v=st.v, Omega=st.Omega, t=0.01)
        out = pc.update(st, ref)
        np.testing.assert_array_equal(out.dOmega_d, 0.0)   # warm start, second sample
        assert np.linalg.norm(out.Omega_d) < 1.0           # no Ω_d/h spike across the jump


# ------------------------------------------------------ the fast form and the batch kernel
CLAMPS = ((0.0, math.inf), (5.0, 60.0))           # unclamped; clamped (|φ̄_c| often > 60)
# s_d_switch, s_d_return: the default, and a wide band (scaled to each method's ‖r3d × s_d‖)
# so that the branch flips often
HYSTERESIS = {'prop1': ((0.2, 0.4), (3.0, 3.6)), 'prop2': ((0.2, 0.4), (0.9, 1.1)),
              'heading': ((0.2, 0.4), (0.85, 0.95)), 'body': ((0.2, 0.4), (0.85, 0.95))}
DIAG_P, DIAG_L = ((30.0, 0.0, 0.0), (0.0, 35.0, 0.0), (0.0, 0.0, 40.0)), \
    ((20.0, 0.0, 0.0), (0.0, 22.0, 0.0), (0.0, 0.0, 25.0))
OUTPUTS = ('phi_c', 'f', 'R_d', 'Omega_d', 'dOmega_d')


def _random_state(rng, t):
    return RigidBodyState(R=matrix_from_quat_wxyz(rng.normal(size=4)), b=rng.normal(size=3),
                          v=rng.normal(size=3), Omega=rng.normal(size=3) * 2.0, t=t)


def _random_ref(rng, t, with_yaw):
    yaw = float(rng.uniform(-4, 4)) if with_yaw else None
    return FlatOutput(t=t, b=rng.normal(size=3), v=rng.normal(size=3),
                      a=rng.normal(size=3) * 3.0, j=rng.normal(size=3) * 5.0,
                      s=rng.normal(size=3) * 10.0, yaw=yaw,
                      yaw_rate=float(rng.normal()) if with_yaw else 0.0,
                      yaw_acc=float(rng.normal()) if with_yaw else 0.0)


def _tols(bounds, state, ref, out) -> dict:
    """Allowed differences between two forms for this step (roundoff.PositionBounds)."""
    e = bounds.step(state, ref, out)
    return {k: (v if k == 'ambiguous' else 2.0 * roundoff.SAFETY * v) for k, v in e.items()}


def _assert_within(got: dict, ref: AttitudeTarget, tols: dict, what: str) -> float:
    """Every output within its bound; returns the largest |difference| / bound."""
    worst = 0.0
    for name in OUTPUTS:
        d = float(np.max(np.abs(np.asarray(got[name]) - np.asarray(getattr(ref, name)))))
        assert d <= tols[name], f'{what}: {name} differs by {d:.3e} > bound {tols[name]:.3e}'
        if tols[name] > 0.0:
            worst = max(worst, d / tols[name])
    return worst


def _cases(rng, s_d, every=True):
    """(gains, sequence of (state, ref)) for every clamp × hysteresis band (or, with
    ``every`` False, two of them: unclamped with the wide band, clamped with the default
    one): random jumps in everything, t increasing (steps back once, to check the reset)."""
    combos = [(c, hb) for c in CLAMPS for hb in HYSTERESIS[s_d]]
    for (f_min, f_max), (sw, ret) in (combos if every else combos[1:3]):
        seq, t = [], 0.0
        for k in range(60):
            t = t + 0.01 if k != 30 else 0.0
            st = _random_state(rng, t)
            rf = _random_ref(rng, t, with_yaw=k % 3 != 0)
            if k % 4 == 0:  # near hover: φ̄_c ≈ m g e3, the scaled and unscaled cases
                rf = FlatOutput(t=t, b=st.b.copy(), v=st.v.copy(), a=np.zeros(3), j=rf.j,
                                s=rf.s, yaw=rf.yaw, yaw_rate=rf.yaw_rate, yaw_acc=rf.yaw_acc)
            seq.append((st, rf))
        yield (f_min, f_max, sw, ret), seq


@pytest.mark.parametrize('drag', DRAGS)
@pytest.mark.parametrize('s_d', S_D_METHODS)
@pytest.mark.parametrize('omega_d', OMEGA_D_METHODS)
def test_fast_form_equals_reference(s_d, omega_d, drag):
    rng = np.random.default_rng(S_D_METHODS.index(s_d) * 10 + OMEGA_D_METHODS.index(omega_d))
    h = 0.01
    branches, flips, ratios = set(), 0, []
    for (f_min, f_max, sw, ret), seq in _cases(rng, s_d):
        gains = PositionGains(P=DIAG_P, L_v=DIAG_L, f_min=f_min, f_max=f_max, s_d_method=s_d,
                              mu=4.0, s_d_switch=sw, s_d_return=ret, omega_d_method=omega_d,
                              default_yaw=0.3, drag=drag)
        fast, ref_ctl = FastPositionController(M, G, gains, h), PositionController(M, G, gains, h)
        bounds, last = roundoff.PositionBounds(M, G, gains, h), 0
        for k, (st, rf) in enumerate(seq):
            a, b = fast.update(st, rf), ref_ctl.update(st, rf)
            tols = _tols(bounds, st, rf, b)
            assert a.t == b.t and a.s_d_branch == b.s_d_branch, k
            assert fast.branch == ref_ctl.branch and fast.switches == ref_ctl.switches
            assert isinstance(a, AttitudeTarget) and isinstance(a.R_d, np.ndarray)
            if not tols['ambiguous']:
                ratios.append(_assert_within({n: getattr(a, n) for n in OUTPUTS}, b, tols,
                                             f'{s_d}/{omega_d} k={k}'))
            branches.add(a.s_d_branch)
            flips += a.s_d_branch != last
            last = a.s_d_branch
    # the comparison covered both s_d branches and the hysteresis switching, and the
    # bounds are not vacuous: the forms do differ (by up to a fair share of the bound)
    assert branches == {0, 1} and flips > 5
    assert 0.0 < max(ratios) <= 1.0


@pytest.mark.parametrize('drag', DRAGS)
@pytest.mark.parametrize('s_d', S_D_METHODS)
@pytest.mark.parametrize('omega_d', OMEGA_D_METHODS)
def test_batch_kernel_equals_reference(s_d, omega_d, drag):
    """N = 8 vehicles, one shared reference per step, random states: every vehicle equals
    its own reference controller (branch, switches, outputs within their bounds)."""
    rng = np.random.default_rng(100 + S_D_METHODS.index(s_d) * 10
                                + OMEGA_D_METHODS.index(omega_d))
    h, n = 0.01, 8
    flips = 0
    for (f_min, f_max, sw, ret), seq in _cases(rng, s_d, every=False):
        gains = PositionGains(P=DIAG_P, L_v=DIAG_L, f_min=f_min, f_max=f_max, s_d_method=s_d,
                              mu=4.0, s_d_switch=sw, s_d_return=ret, omega_d_method=omega_d,
                              default_yaw=0.3, drag=drag)
        law = BatchPositionLaw(M, G, gains, h, n)
        refs = [PositionController(M, G, gains, h) for _ in range(n)]
        bounds = [roundoff.PositionBounds(M, G, gains, h) for _ in range(n)]
        for k, (_, rf) in enumerate(seq):
            if k == 30:
                law.reset()  # the time step back: the kernel's owner resets it
            sts = [_random_state(rng, rf.t) for _ in range(n)]
            if k % 4 == 0:
                sts = [RigidBodyState(R=s.R, b=rf.b + 0.01 * rng.normal(size=3), v=rf.v,
                                      Omega=s.Omega, t=rf.t) for s in sts]
            soa = [np.ascontiguousarray(np.moveaxis(np.array([getattr(s, x) for s in sts]), 0, -1))
                   for x in ('R', 'b', 'v', 'Omega')]
            phi, f, R_d, W_d, dW_d = (x.copy() for x in law.update(*soa, rf))
            for i, st in enumerate(sts):
                b = refs[i].update(st, rf)
                tols = _tols(bounds[i], st, rf, b)
                assert law.branch[i] == b.s_d_branch and law.switches[i] == refs[i].switches
                if not tols['ambiguous']:
                    _assert_within({'phi_c': phi[:, i], 'f': f[i], 'R_d': R_d[:, :, i],
                                    'Omega_d': W_d[:, i], 'dOmega_d': dW_d[:, i]}, b, tols,
                                   f'{s_d}/{omega_d} k={k} vehicle {i}')
        flips += int(law.switches.sum())
    assert flips > 5


def test_batch_body_fallback_derivatives_sparse_and_dense_paths_agree():
    """ṡ_d, s̈_d of the 'body' s_d: when few vehicles are on the fallback branch only theirs
    are overwritten, when many np.where selects; the values are the same, and they are
    ṡ = R(Ω × e), s̈ = R(Ω × (Ω × e)) to the round-off of ≤ 6 (12) operations on
    quantities of size ‖Ω‖ (‖Ω‖²), in either form."""
    rng = np.random.default_rng(4)
    n = 40
    law = BatchPositionLaw(M, G, PositionGains(s_d_method='body'), 0.01, n)
    R = np.transpose(np.array([exp_so3(rng.normal(size=3)) for _ in range(n)]), (1, 2, 0))
    W = rng.normal(size=(3, n)) * 2.0
    law._RW = (R, W)
    zero = np.zeros((3, n))
    sparse = np.zeros(n, dtype=bool)
    sparse[[3, 17]] = True
    dense = sparse | (np.arange(n) % 2 == 0)
    # copies: the kernel's results live in its scratch until its next call
    ds_s, dds_s = (x.copy() for x in law._derivs(sparse, zero, zero, None))
    ds_d, dds_d = law._derivs(dense, zero, zero, None)
    for i in range(n):
        if sparse[i] == dense[i]:
            assert np.array_equal(ds_s[:, i], ds_d[:, i])
            assert np.array_equal(dds_s[:, i], dds_d[:, i])
        e = np.eye(3)[1 if dense[i] else 0]
        Om = W[:, i]
        w = float(np.linalg.norm(Om))
        tol1 = roundoff.SAFETY * 2.0 * 6.0 * roundoff.U * w
        tol2 = roundoff.SAFETY * 2.0 * 12.0 * roundoff.U * w * w
        assert np.max(np.abs(ds_d[:, i] - R[:, :, i] @ np.cross(Om, e))) <= tol1
        assert np.max(np.abs(dds_d[:, i] - R[:, :, i] @ np.cross(Om, np.cross(Om, e)))) <= tol2


def test_fast_and_batch_forms_take_diagonal_gains_only():
    full = PositionGains(P=((30.0, 2.0, 0.0), (2.0, 35.0, 0.0), (0.0, 0.0, 40.0)))
    PositionController(M, G, full, 0.01)          # the reference takes any P
    with pytest.raises(ValueError, match='FastPositionController: P must be a diagonal'):
        FastPositionController(M, G, full, 0.01)
    with pytest.raises(ValueError, match='BatchPositionLaw: P must be a diagonal'):
        BatchPositionLaw(M, G, full, 0.01, 3)
    with pytest.raises(ValueError, match='s_d_method'):
        BatchPositionLaw(M, G, PositionGains(s_d_method='nope'), 0.01, 3)


def _bad_inputs():
    rng = np.random.default_rng(3)
    st, rf = _random_state(rng, 0.5), _random_ref(rng, 0.5, with_yaw=True)
    for name in ('R', 'b', 'v', 'Omega'):
        val = getattr(st, name).copy()
        val.flat[1] = np.nan
        yield f'state.{name}', _replace(st, **{name: val}), rf
    for name in ('b', 'v', 'a', 'j', 's'):
        val = getattr(rf, name).copy()
        val[2] = np.inf
        yield f'ref.{name}', st, _replace(rf, **{name: val})
    yield 'ref.yaw_acc', st, _replace(rf, yaw_acc=math.nan)


@pytest.mark.filterwarnings('ignore::RuntimeWarning')  # the reference's numpy NaN warnings
@pytest.mark.parametrize('omega_d', OMEGA_D_METHODS)
@pytest.mark.parametrize('field, state, ref', list(_bad_inputs()))
def test_fast_form_names_the_non_finite_field(omega_d, field, state, ref):
    gains = PositionGains(s_d_method='heading', omega_d_method=omega_d)
    fast = FastPositionController(M, G, gains, 0.01)
    ref_ctl = PositionController(M, G, gains, 0.01)
    try:
        ref_ctl.update(state, ref)
    except ValueError as exc:
        expected = str(exc)
    else:  # e.g. a non-finite jerk/snap/yaw rate is not read by the finite difference
        expected = None
    if expected is None:
        a, b = fast.update(state, ref), PositionController(M, G, gains, 0.01).update(state, ref)
        tol = roundoff.tol(roundoff.position_law_bounds(M, G, gains, state, ref,
                                                        b.s_d_branch)['R_d'])
        assert np.max(np.abs(a.R_d - b.R_d)) <= tol, field
        return
    with pytest.raises(ValueError) as info:
        fast.update(state, ref)
    assert str(info.value) == expected and field in expected
