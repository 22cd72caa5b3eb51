"""The rotor mixer, eq. (44) with priority saturation (core/laws/mixer.py), in its three forms.

Physics checked: the matrix K equals the wrench of four rotors built from the geometry
(positions r_i, thrust −k_f ω̄² b3 at each, drag ±k_τ ω̄² b3) of the documented layout
(1 front, 2 right, 3 back, 4 left); K⁻¹K = I; the first row gives f > 0 (NOTES.md item 3a);
positive roll comes from rotor 4, positive pitch from rotor 1; feasible commands are
reproduced exactly; infeasible ones stay inside [ω_min², ω_max²] and keep roll/pitch
exactly when they fit, then thrust, then the largest feasible fraction of yaw; a plain
per-rotor clip loses roll/pitch and thrust on the same commands (NOTES.md item 14).
The fast scalar form (:class:`FastMixer`) and the batch kernel (:class:`BatchMixer`, both
of its saturation paths) equal the reference to the round-off bound of each wrench
(test/roundoff.py), with the same saturation decisions.
"""
import math

import numpy as np
import pytest

import roundoff
from quad_geometric_control.core.laws.mixer import (
    BatchMixer, FastMixer, Mixer, RotorParams, mixer_matrix)

ROTOR = RotorParams()   # k_f 2.5e-5, c_tauf 8.004e-4 m, D 0.315 m, 100…1000 rad/s
M, G = 4.34, 9.81
E3 = np.array([0.0, 0.0, 1.0])


def _wrench_from_geometry(omega_sq, rotor=ROTOR):
    """Σ_i r_i × (−k_f ω̄_i² e3) and Σ ±k_τ ω̄_i² e3 (FRD), rotors 2 and 4 giving +b3."""
    D = rotor.D
    pos = [np.array([D, 0, 0]), np.array([0, D, 0]), np.array([-D, 0, 0]), np.array([0, -D, 0])]
    drag_sign = [-1.0, 1.0, -1.0, 1.0]
    f, tau = 0.0, np.zeros(3)
    for r, sgn, w2 in zip(pos, drag_sign, omega_sq):
        F = -rotor.k_f * w2 * E3
        f += rotor.k_f * w2          # magnitude along −b3
        tau += np.cross(r, F) + sgn * rotor.k_tau * w2 * E3
    return f, tau


def test_matrix_is_the_geometry_of_the_documented_layout():
    mix = Mixer(ROTOR)
    rng = np.random.default_rng(1)
    for w2 in rng.uniform(ROTOR.omega_min ** 2, ROTOR.omega_max ** 2, size=(50, 4)):
        f, tau = _wrench_from_geometry(w2)
        f2, tau2 = mix.wrench_from_omega_sq(w2)
        assert f2 == pytest.approx(f, rel=1e-14)
        np.testing.assert_allclose(tau2, tau, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(mix.K_inv @ mix.K, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(mix.K @ mix.K_inv, np.eye(4), atol=1e-9)
    K = mixer_matrix(ROTOR.k_f, ROTOR.k_tau, ROTOR.D)
    assert np.all(K[0] > 0.0)                 # eq. (44) first row +k_f (item 3a)
    assert ROTOR.k_tau == pytest.approx(ROTOR.k_f * 8.004e-4)


def test_first_row_gives_positive_thrust_and_hover_is_symmetric():
    mix = Mixer(ROTOR)
    f, _ = mix.wrench_from_omega_sq(np.full(4, 500.0 ** 2))
    assert f == pytest.approx(4 * ROTOR.k_f * 500.0 ** 2) and f > 0.0
    res = mix.mix(M * G, np.zeros(3))
    assert not res.saturated
    np.testing.assert_allclose(res.omega_sq, M * G / (4 * ROTOR.k_f), rtol=1e-14)
    np.testing.assert_allclose(res.omega, np.sqrt(res.omega_sq))
    assert res.f == pytest.approx(M * G, rel=1e-14)


@pytest.mark.parametrize('axis, faster, slower', [(0, 3, 1), (1, 0, 2), (2, (1, 3), (0, 2))])
def test_torque_comes_from_the_right_rotors(axis, faster, slower):
    """+roll (τ1) from rotor 4 (left, index 3), +pitch (τ2) from rotor 1 (front, index 0),
    +yaw (τ3) from rotors 2 and 4 (their drag torque is +b3)."""
    mix = Mixer(ROTOR)
    tau = np.zeros(3)
    tau[axis] = 0.02 if axis == 2 else 0.5
    res = mix.mix(M * G, tau)
    hover = M * G / (4 * ROTOR.k_f)
    assert not res.saturated
    w2 = res.omega_sq
    assert np.all(w2[list(np.atleast_1d(faster))] > hover)
    assert np.all(w2[list(np.atleast_1d(slower))] < hover)
    f, tau_geo = _wrench_from_geometry(w2)
    np.testing.assert_allclose(tau_geo, tau, atol=1e-12)
    assert f == pytest.approx(M * G)


def _feasible_box(mix, w2):
    return np.all(w2 >= mix.u_min * (1 - 1e-12)) and np.all(w2 <= mix.u_max * (1 + 1e-12))


def test_feasible_commands_are_exact():
    mix = Mixer(ROTOR)
    rng = np.random.default_rng(2)
    n = 0
    for _ in range(2000):
        w2 = rng.uniform(mix.u_min, mix.u_max, 4)
        f, tau = mix.wrench_from_omega_sq(w2)
        res = mix.mix(f, tau)
        assert not res.saturated
        assert np.max(np.abs(res.omega_sq / w2 - 1.0)) < 1e-9
        assert abs(res.f / f - 1.0) < 1e-12 and np.max(np.abs(res.tau - tau)) < 1e-12
        n += 1
    assert n == 2000


def _random_commands(rng, n):
    """Thrust near hover, roll/pitch up to a few N·m, yaw up to several N·m (the law's
    demand on the paper's helix, NOTES.md item 14)."""
    f = rng.uniform(10.0, 95.0, n)
    tau = np.column_stack([rng.normal(0, 2.0, n), rng.normal(0, 2.0, n), rng.normal(0, 3.0, n)])
    return f, tau


def test_saturated_commands_stay_in_band_and_follow_the_priority():
    mix = Mixer(ROTOR)
    lo, hi = mix.u_min, mix.u_max
    kf, D = ROTOR.k_f, ROTOR.D
    rng = np.random.default_rng(3)
    f, tau = _random_commands(rng, 5000)
    counts = dict(sat=0, rp_exact=0, f_exact=0, yaw_partial=0)
    for fi, ti in zip(f, tau):
        res = mix.mix(fi, ti)
        w2 = res.omega_sq
        assert _feasible_box(mix, w2)
        u = mix.K @ w2
        assert abs(u[0] - res.f) < 1e-12 * res.f and np.max(np.abs(u[1:] - res.tau)) < 1e-12
        assert np.max(np.abs(res.omega_sq_unsat - mix.K_inv @ [fi, *ti])) < 1e-9 * hi
        if not res.saturated:
            continue
        counts['sat'] += 1
        # 1. roll/pitch: exact when they fit by themselves (rotor pair differences in band)
        rp_span = max(abs(ti[0]) / (kf * D), abs(ti[1]) / (kf * D))   # ω̄² difference needed
        if rp_span <= hi - lo:
            assert np.max(np.abs(res.tau[:2] - ti[:2])) < 1e-9 * (1.0 + np.abs(ti[:2]).max())
            counts['rp_exact'] += 1
            # 2. thrust: exact if the roll/pitch pattern fits around the requested collective
            c_rp = mix.K_inv[:, 1:3] @ ti[:2]
            base = fi / (4 * kf)
            if lo <= base + c_rp.min() and base + c_rp.max() <= hi:
                assert res.f == pytest.approx(fi, rel=1e-12)
                counts['f_exact'] += 1
            else:   # moved as little as possible: to the nearest collective that fits
                f_near = min(max(fi, 4 * kf * (lo - c_rp.min())), 4 * kf * (hi - c_rp.max()))
                assert res.f == pytest.approx(f_near, rel=1e-12)
                assert abs(res.f - fi) > 0.0
        else:       # roll/pitch scaled down together: direction kept
            assert np.cross(np.r_[res.tau[:2], 0.0], np.r_[ti[:2], 0.0])[2] == pytest.approx(
                0.0, abs=1e-9 * np.linalg.norm(ti[:2]) ** 2)
            assert res.tau[:2] @ ti[:2] > 0.0
        # 3. yaw: the same sign, a fraction α ∈ [0, 1] of the demand, and maximal
        alpha = res.tau[2] / ti[2]
        assert -1e-12 <= alpha <= 1.0 + 1e-12
        if alpha < 1.0 - 1e-9:
            counts['yaw_partial'] += 1
            at_bound = np.isclose(w2, lo, rtol=1e-9) | np.isclose(w2, hi, rtol=1e-9)
            assert at_bound.any()     # more yaw would leave the band
    # the random set exercises every branch
    assert counts['sat'] > 1000 and counts['rp_exact'] > 500 and counts['f_exact'] > 300
    assert counts['yaw_partial'] > 500


def test_priority_beats_plain_clip():
    """Hover thrust, 0.5 N·m of roll, 2 N·m of yaw (NOTES.md item 14: ~50× what the rotors
    can give). Priority: roll exact, thrust exact, yaw reduced to what fits. Plain clip:
    roll, pitch and thrust all wrong."""
    mix = Mixer(ROTOR)
    f, tau = M * G, np.array([0.5, 0.0, 2.0])
    res = mix.mix(f, tau)
    assert res.saturated and np.any(res.omega_sq_unsat < 0.0)   # eq. (44) infeasible
    np.testing.assert_allclose(res.tau[:2], tau[:2], atol=1e-12)
    assert res.f == pytest.approx(f, rel=1e-12)
    assert 0.0 < res.tau[2] < 0.05          # yaw authority at hover is ~0.04 N·m
    clip = np.clip(res.omega_sq_unsat, mix.u_min, mix.u_max)
    f_c, tau_c = mix.wrench_from_omega_sq(clip)
    assert abs(tau_c[0] - tau[0]) > 0.2        # roll lost or reversed
    assert abs(f_c - f) > 5.0                  # several newtons of thrust lost or gained
    # the yaw the clip produces is no better than the priority's
    assert abs(tau_c[2]) <= abs(res.tau[2]) * 1.5 + 1e-3


def test_extreme_commands_are_finite_and_in_band():
    mix = Mixer(ROTOR)
    for f, tau in ((0.0, np.zeros(3)), (1e4, np.zeros(3)), (-5.0, np.zeros(3)),
                   (M * G, np.array([100.0, -100.0, 100.0])), (0.0, np.array([0, 0, -50.0]))):
        res = mix.mix(f, tau)
        assert np.all(np.isfinite(res.omega)) and _feasible_box(mix, res.omega_sq)
    res = mix.mix(1e4, np.zeros(3))
    assert res.f == pytest.approx(ROTOR.thrust_max)
    res = mix.mix(0.0, np.zeros(3))
    assert res.f == pytest.approx(ROTOR.thrust_min)


@pytest.mark.parametrize('f, tau, field', [(math.nan, [0.0, 0.0, 0.0], 'f'),
                                           (40.0, [0.0, math.inf, 0.0], 'tau'),
                                           (40.0, [0.0, 0.0, math.nan], 'tau')])
def test_non_finite_command_is_rejected(f, tau, field):
    with pytest.raises(ValueError, match=f'mixer: {field} must be finite'):
        Mixer(ROTOR).mix(f, np.array(tau))


# ------------------------------------------------------ the fast form and the batch kernel
def _wrenches(rng, n):
    """Feasible … roll/pitch alone out of band, and negative thrust."""
    for k in range(n):
        scale = (0.01, 0.5, 5.0, 50.0)[k % 4]
        tau = rng.normal(size=3) * scale * np.array([1.0, 1.0, 0.1])
        yield float(rng.uniform(-5.0, 120.0)), tau


_REF = Mixer(ROTOR)


def _assert_mix_within(got: dict, ref, f, tau, what):
    b = roundoff.mixer_bounds(f, tau, _REF)
    if b['band_margin'] > roundoff.tol(b['omega_sq_unsat']):
        assert got['saturated'] == ref.saturated, what   # not at a band edge: same decision
    for name in ('omega', 'omega_sq', 'omega_sq_unsat', 'f', 'tau'):
        d = float(np.max(np.abs(np.asarray(got[name]) - np.asarray(getattr(ref, name)))))
        assert d <= roundoff.tol(b[name]), f'{what}: {name} differs by {d:.3e}'


def test_fast_form_equals_reference_including_saturation():
    rng = np.random.default_rng(11)
    fast, ref_mix = FastMixer(ROTOR), Mixer(ROTOR)
    sat = 0
    for f, tau in _wrenches(rng, 3000):
        a, b = fast.mix(f, tau), ref_mix.mix(f, tau)
        assert isinstance(a.omega, np.ndarray) and isinstance(a.saturated, bool)
        _assert_mix_within({k: getattr(a, k) for k in ('omega', 'omega_sq', 'omega_sq_unsat',
                                                       'f', 'tau', 'saturated')},
                           b, f, tau, f'({f}, {tau})')
        sat += b.saturated
    assert 300 < sat < 2900  # both branches exercised


def test_fast_form_names_the_non_finite_input():
    fast, ref_mix = FastMixer(ROTOR), Mixer(ROTOR)
    for f, tau in ((math.nan, np.zeros(3)), (40.0, np.array([0.0, math.inf, 0.0]))):
        with pytest.raises(ValueError) as expected:
            ref_mix.mix(f, tau)
        with pytest.raises(ValueError) as got:
            fast.mix(f, tau)
        assert str(got.value) == str(expected.value)


def test_batch_kernel_whole_block_and_gathered_paths_equal_reference():
    """Most vehicles saturating (whole-block path, no gathers) and few saturating (gathered
    path) give identical rotor speeds for the same wrench (the same operations on the same
    numbers), and both equal Mixer.mix to the round-off bound."""
    rng = np.random.default_rng(21)
    m = 60
    f_sat = rng.uniform(0.0, 80.0, m)
    tau_sat = rng.normal(size=(3, m)) * np.array([[6.0], [6.0], [0.5]])
    few = 400  # padding of gentle hover wrenches
    f_pad = np.full(few, 42.0)
    tau_pad = rng.normal(size=(3, few)) * 1e-3
    mixer = BatchMixer(ROTOR)
    w_whole, fa_w, ta_w, sat_w = (x.copy() for x in mixer.mix(f_sat, tau_sat.copy()))
    assert sat_w.mean() > 0.25, 'the whole-block path must be taken'
    w_g, fa_g, ta_g, sat_g = mixer.mix(np.concatenate([f_sat, f_pad]),
                                       np.concatenate([tau_sat, tau_pad], axis=1))
    assert 0 < sat_g.mean() < 0.25, 'the gathered path must be taken'
    assert np.array_equal(sat_w, sat_g[:m])
    assert np.array_equal(w_whole, w_g[:, :m])
    assert np.array_equal(fa_w, fa_g[:m]) and np.array_equal(ta_w, ta_g[:, :m])
    ref = Mixer(ROTOR)
    for i in range(m + few):
        f_i = f_sat[i] if i < m else f_pad[i - m]
        t_i = tau_sat[:, i] if i < m else tau_pad[:, i - m]
        mx = ref.mix(f_i, t_i)
        _assert_mix_within({'omega': np.sqrt(w_g[:, i]), 'omega_sq': w_g[:, i],
                            'omega_sq_unsat': mx.omega_sq_unsat, 'f': fa_g[i],
                            'tau': ta_g[:, i], 'saturated': bool(sat_g[i])},
                           mx, f_i, t_i, f'vehicle {i}')


def test_batch_kernel_equals_reference_over_random_wrenches():
    rng = np.random.default_rng(12)
    f, tau = zip(*_wrenches(rng, 2000))
    f, tau = np.array(f), np.array(tau).T.copy()
    w, fa, ta, sat = BatchMixer(ROTOR).mix(f, tau)
    ref = Mixer(ROTOR)
    for i in range(len(f)):
        mx = ref.mix(f[i], tau[:, i])
        _assert_mix_within({'omega': np.sqrt(w[:, i]), 'omega_sq': w[:, i],
                            'omega_sq_unsat': mx.omega_sq_unsat, 'f': fa[i], 'tau': ta[:, i],
                            'saturated': bool(sat[i])}, mx, f[i], tau[:, i], f'wrench {i}')
    assert 0.1 < sat.mean() < 0.9
