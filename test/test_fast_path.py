"""The fast control path (core/fast_control.py) against the reference stages.

The fast stages are the reference equations written on floats. They cannot agree bit for
bit — the reference's numpy products use BLAS, whose fused multiply-adds round differently
— so the checks are:

* per call, over thousands of seeded random states and references and every option
  (s_d method, Ω_d method, hysteresis, ε, the literal p = 0.75, thrust clamps, full and
  diagonal gains): R_d, Ω_d, Ω̇_d, φ̄_c, f, τ and the mixer's outputs agree to 1e-12
  relative to max(1, ‖value‖); the s_d branch, switch count and saturation flag exactly.
  τ from a state (Q, ω recomputed) is compared where the law is well conditioned: within
  round-off of s_K = 0 or ψ = 0 it is not (a test below shows one ulp of R moving the
  reference's τ by > 1e-6), and there τ is compared from the same Q, ω;
* whole closed-loop runs of config/paper_helix_rotors.yaml and config/helix_tuned.yaml: every
  logged signal agrees to 1e-10 of its peak magnitude. (On the tuned set that is near the
  floor: the loop itself amplifies round-off ~1e6 over 5 s — one ulp in b(0) moves the
  reference by ~1e-10 — so the bound there is the larger of 1e-10 and twice that.)
* the same ValueError, naming the same field, for non-finite inputs.
"""
import itertools
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from quad_geometric_control.core.attitude_control import (
    AttitudeGains, FiniteTimeAttitudeController, finite_time_torque, psi_vec, s_K, z_K)
from quad_geometric_control.core.closed_loop import (
    FastStages, Stages, build_stages, run_closed_loop)
from quad_geometric_control.core.fast_control import (
    FastFiniteTimeAttitudeController, FastMixer, FastPositionController,
    fast_finite_time_torque)
from quad_geometric_control.core.mixer import Mixer, RotorParams
from quad_geometric_control.core.params import load_scenario
from quad_geometric_control.core.position_control import (
    OMEGA_D_METHODS, S_D_METHODS, PositionController, PositionGains)
from quad_geometric_control.core.so3 import exp_so3, matrix_from_quat_wxyz
from quad_geometric_control.core.types import AttitudeTarget, FlatOutput, RigidBodyState

CONFIG = Path(__file__).resolve().parents[1] / 'config'
MASS, G = 4.34, 9.81
J_PAPER = np.diag([0.0820, 0.0845, 0.1377])
TOL = 1e-12


def _close(a, b, what, tol=TOL):
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    err = np.abs(a - b) / max(1.0, float(np.max(np.abs(b))))   # relative to the quantity
    assert np.all(err <= tol), f'{what}: fast {a.tolist()} vs reference {b.tolist()}'


def _rotation(rng):
    return matrix_from_quat_wxyz(rng.normal(size=4))


def _state(rng, t):
    return RigidBodyState(R=_rotation(rng), b=rng.normal(size=3), v=rng.normal(size=3),
                          Omega=rng.normal(size=3) * 2.0, t=t)


def _ref(rng, t, with_yaw):
    yaw = float(rng.uniform(-4, 4)) if with_yaw else None
    return FlatOutput(t=t, b=rng.normal(size=3), v=rng.normal(size=3),
                      a=rng.normal(size=3) * 3.0, j=rng.normal(size=3) * 5.0,
                      s=rng.normal(size=3) * 10.0, yaw=yaw,
                      yaw_rate=float(rng.normal()) if with_yaw else 0.0,
                      yaw_acc=float(rng.normal()) if with_yaw else 0.0)


# ------------------------------------------------------------------- position stage
FULL_P = ((30.0, 2.0, -1.0), (2.0, 35.0, 0.5), (-1.0, 0.5, 40.0))
FULL_L = ((20.0, -1.0, 0.3), (-1.0, 22.0, 0.0), (0.3, 0.0, 25.0))
CLAMPS = ((0.0, math.inf), (5.0, 60.0))           # unclamped; clamped (|φ̄_c| often > 60)
# s_d_switch, s_d_return: the default, and a wide band (scaled to each method's ‖r3d × s_d‖)
# so that the branch flips often
HYSTERESIS = {'prop1': ((0.2, 0.4), (3.0, 3.6)), 'prop2': ((0.2, 0.4), (0.9, 1.1)),
              'heading': ((0.2, 0.4), (0.85, 0.95)), 'body': ((0.2, 0.4), (0.85, 0.95))}


@pytest.mark.parametrize('s_d', S_D_METHODS)
@pytest.mark.parametrize('omega_d', OMEGA_D_METHODS)
def test_position_stage_agrees_with_reference(s_d, omega_d):
    rng = np.random.default_rng(abs(hash((s_d, omega_d))) % 2**32)
    h = 0.01
    branches = set()
    flips = 0
    for (f_min, f_max), (sw, ret), full in itertools.product(CLAMPS, HYSTERESIS[s_d],
                                                            (False, True)):
        gains = PositionGains(P=FULL_P if full else PositionGains.P,
                              L_v=FULL_L if full else PositionGains.L_v,
                              f_min=f_min, f_max=f_max, s_d_method=s_d, mu=4.0,
                              s_d_switch=sw, s_d_return=ret, omega_d_method=omega_d,
                              default_yaw=0.3)
        fast = FastPositionController(MASS, G, gains, h)
        ref_ctl = PositionController(MASS, G, gains, h)
        t = 0.0
        last = 0
        for k in range(60):
            # a smooth-ish attitude history (finite differences) with random jumps in
            # everything else; t steps back once to check the reset
            t = t + h if k != 30 else 0.0
            st = _state(rng, t)
            rf = _ref(rng, t, with_yaw=k % 3 != 0)
            if k % 4 == 0:  # near hover: φ̄_c ≈ m g e3, the scaled and unscaled cases
                rf = replace(rf, b=st.b.copy(), v=st.v.copy(), a=np.zeros(3))
            a = fast.update(st, rf)
            b = ref_ctl.update(st, rf)
            for name in ('R_d', 'Omega_d', 'dOmega_d', 'phi_c'):
                _close(getattr(a, name), getattr(b, name), f'{s_d}/{omega_d} {name} k={k}')
            _close(a.f, b.f, f'{s_d}/{omega_d} f')
            assert a.t == b.t and a.s_d_branch == b.s_d_branch
            assert isinstance(a, AttitudeTarget) and isinstance(a.R_d, np.ndarray)
            assert fast.branch == ref_ctl.branch and fast.switches == ref_ctl.switches
            branches.add(a.s_d_branch)
            flips += a.s_d_branch != last
            last = a.s_d_branch
    # the comparison covered both s_d branches and the hysteresis switching
    assert branches == {0, 1} and flips > 5


def test_position_stage_R_d_within_a_few_ulps():
    """R_d differs from the reference only by the rounding of its two norms."""
    rng = np.random.default_rng(7)
    for s_d in S_D_METHODS:
        gains = PositionGains(s_d_method=s_d)
        fast = FastPositionController(MASS, G, gains, 0.01)
        ref_ctl = PositionController(MASS, G, gains, 0.01)
        for k in range(200):
            st, rf = _state(rng, 0.01 * k), _ref(rng, 0.01 * k, with_yaw=True)
            d = fast.update(st, rf).R_d - ref_ctl.update(st, rf).R_d
            assert np.max(np.abs(d)) <= 4 * np.finfo(float).eps


def _bad_inputs():
    rng = np.random.default_rng(3)
    st, rf = _state(rng, 0.5), _ref(rng, 0.5, with_yaw=True)
    for name in ('R', 'b', 'v', 'Omega'):
        val = getattr(st, name).copy()
        val.flat[1] = np.nan
        yield f'state.{name}', replace(st, **{name: val}), rf
    for name in ('b', 'v', 'a', 'j', 's'):
        val = getattr(rf, name).copy()
        val[2] = np.inf
        yield f'ref.{name}', st, replace(rf, **{name: val})
    yield 'ref.yaw_acc', st, replace(rf, yaw_acc=math.nan)


@pytest.mark.filterwarnings('ignore::RuntimeWarning')  # the reference's numpy NaN warnings
@pytest.mark.parametrize('omega_d', OMEGA_D_METHODS)
@pytest.mark.parametrize('field, state, ref', list(_bad_inputs()))
def test_position_stage_names_the_non_finite_field(omega_d, field, state, ref):
    gains = PositionGains(s_d_method='heading', omega_d_method=omega_d)
    fast = FastPositionController(MASS, G, gains, 0.01)
    ref_ctl = PositionController(MASS, G, gains, 0.01)
    try:
        ref_ctl.update(state, ref)
    except ValueError as exc:
        expected = str(exc)
    else:  # e.g. a non-finite jerk/snap/yaw rate is not read by the finite difference
        expected = None
    if expected is None:
        _close(fast.update(state, ref).R_d, ref_ctl.update(state, ref).R_d, field)
        return
    with pytest.raises(ValueError) as info:
        fast.update(state, ref)
    assert str(info.value) == expected and field in expected


# ------------------------------------------------------------------- attitude stage
def _attitude_cases(rng):
    for k in range(400):
        Q = _rotation(rng)
        if k % 50 == 0:
            Q = np.eye(3)                      # s_K = 0 exactly: the ε = 0 special cases
        elif k % 7 == 0:
            Q = exp_so3(rng.normal(size=3) * 1e-4)   # near the equilibrium
        omega = rng.normal(size=3) * (1e-3 if k % 5 == 0 else 1.0)
        if k % 50 == 0:
            omega = np.zeros(3)                # ψ = 0 exactly
        yield Q, omega, rng.normal(size=3), rng.normal(size=3) * 3.0


@pytest.mark.parametrize('p', [4.0 / 3.0, 0.75, 1.1, 1.9])
@pytest.mark.parametrize('eps', [0.0, 0.05])
def test_attitude_torque_agrees_with_reference(p, eps):
    rng = np.random.default_rng(int(p * 100) + int(eps * 1000))
    A = rng.normal(size=(3, 3))
    J_full = J_PAPER + 0.01 * (A @ A.T)        # general SPD inertia model
    for J in (J_PAPER, J_full):
        gains = AttitudeGains(K=(1.2, 1.1, 1.0), L_Omega=((10.0, 0.5, 0.0), (0.5, 10.0, 0.0),
                                                          (0.0, 0.0, 60.0)),
                              k_p=40.0, kappa=2.0, p=p, eps=eps)
        fast = FastFiniteTimeAttitudeController(J, gains)
        ref_ctl = FiniteTimeAttitudeController(J, gains)
        for Q, omega, Wd, dWd in _attitude_cases(rng):
            tau = finite_time_torque(Q, omega, Wd, dWd, J, gains)
            _close(fast_finite_time_torque(Q, omega, Wd, dWd, J, gains), tau, 'tau')
            # the controller, from a state and a target: Q and ω are recomputed and round
            # differently (scalar vs BLAS products), so only where the law is well
            # conditioned — not within ~1e-3 of s_K = 0 or ψ = 0 (see below)
            s = s_K(Q, gains.K)
            psi = psi_vec(omega, z_K(s, gains.a, gains.eps), gains.kappa)
            if min(np.linalg.norm(s), np.linalg.norm(psi)) < 1e-3:
                continue
            R_d = _rotation(rng)
            st = RigidBodyState(R=R_d @ Q, b=np.zeros(3), v=np.zeros(3), Omega=omega + Q.T @ Wd)
            tg = AttitudeTarget(R_d=R_d, Omega_d=Wd, dOmega_d=dWd, phi_c=np.zeros(3), f=40.0)
            _close(fast.update(st, tg), ref_ctl.update(st, tg), 'controller tau')


def test_attitude_law_is_ill_conditioned_at_the_equilibrium():
    """Why the state-level comparison above skips s_K ≈ 0: there the reference itself
    moves by far more than 1e-12 when R changes by one ulp (p near 2, ε = 0: z_K takes
    the direction of the rounding error), so no other rounding can be expected to agree."""
    gains = AttitudeGains(p=1.9, eps=0.0)
    ctl = FiniteTimeAttitudeController(J_PAPER, gains)
    R_d = matrix_from_quat_wxyz([1.0, 0.2, -0.3, 0.1])
    tg = AttitudeTarget(R_d=R_d, Omega_d=np.zeros(3), dOmega_d=np.zeros(3),
                        phi_c=np.zeros(3), f=40.0)
    st = RigidBodyState(R=R_d.copy(), b=np.zeros(3), v=np.zeros(3), Omega=np.zeros(3))
    R1 = R_d.copy()
    R1[0, 1] = np.nextafter(R1[0, 1], 1.0)
    moved = np.max(np.abs(ctl.update(replace(st, R=R1), tg) - ctl.update(st, tg)))
    assert moved > 1e-6


@pytest.mark.filterwarnings('ignore::RuntimeWarning')
def test_attitude_stage_names_the_non_finite_field():
    gains = AttitudeGains()
    fast = FastFiniteTimeAttitudeController(J_PAPER, gains)
    ref_ctl = FiniteTimeAttitudeController(J_PAPER, gains)
    st = RigidBodyState(R=np.eye(3), b=np.zeros(3), v=np.zeros(3), Omega=np.ones(3))
    tg = AttitudeTarget(R_d=np.eye(3), Omega_d=np.zeros(3), dOmega_d=np.zeros(3),
                        phi_c=np.zeros(3), f=40.0)
    bad = np.array([0.0, np.nan, 0.0])
    for s, t, field in ((replace(st, Omega=bad), tg, 'state.Omega'),
                        (st, replace(tg, Omega_d=bad), 'target.Omega_d'),
                        (st, replace(tg, dOmega_d=bad), 'target.dOmega_d')):
        with pytest.raises(ValueError) as expected:
            ref_ctl.update(s, t)
        with pytest.raises(ValueError) as got:
            fast.update(s, t)
        assert str(got.value) == str(expected.value) and field in str(got.value)


# ---------------------------------------------------------------------------- mixer
def test_mixer_agrees_with_reference_including_saturation():
    rng = np.random.default_rng(11)
    rotor = RotorParams()
    fast, ref_mix = FastMixer(rotor), Mixer(rotor)
    sat = 0
    for k in range(3000):
        f = float(rng.uniform(-5.0, 120.0))
        scale = (0.01, 0.5, 5.0, 50.0)[k % 4]  # feasible … roll/pitch alone out of band
        tau = rng.normal(size=3) * scale * np.array([1.0, 1.0, 0.1])
        a, b = fast.mix(f, tau), ref_mix.mix(f, tau)
        assert a.saturated == b.saturated
        for name in ('omega', 'omega_sq', 'tau', 'omega_sq_unsat'):
            _close(getattr(a, name), getattr(b, name), f'mixer {name} ({f}, {tau})')
        _close(a.f, b.f, 'mixer f')
        sat += b.saturated
    assert 300 < sat < 2900  # both branches exercised


def test_mixer_names_the_non_finite_input():
    fast, ref_mix = FastMixer(RotorParams()), Mixer(RotorParams())
    for f, tau in ((math.nan, np.zeros(3)), (40.0, np.array([0.0, math.inf, 0.0]))):
        with pytest.raises(ValueError) as expected:
            ref_mix.mix(f, tau)
        with pytest.raises(ValueError) as got:
            fast.mix(f, tau)
        assert str(got.value) == str(expected.value)


# ------------------------------------------------------------------------ closed loop
def _scaled_error(a, b):
    """Per logged signal: max |a − b| over the run / max(1, max |b|)."""
    return {k: float(np.max(np.abs(a[k] - b[k])) / max(1.0, float(np.max(np.abs(b[k])))))
            for k in b}


def test_build_stages_selects_the_implementation():
    sc = load_scenario(CONFIG / 'paper_helix.yaml')
    fast, ref = build_stages(sc), build_stages(sc, fast=False)
    assert isinstance(fast, FastStages) and isinstance(fast.position, FastPositionController)
    assert isinstance(fast.attitude, FastFiniteTimeAttitudeController)
    assert isinstance(fast.mixer, FastMixer)
    assert type(ref) is Stages and type(ref.position) is PositionController
    assert type(ref.mixer) is Mixer


# the paper's gains on the rotor-limited plant: with ideal actuators (paper_helix.yaml) the
# unsaturated yaw chatter of the ε = 0 law amplifies round-off chaotically within seconds
@pytest.mark.parametrize('name', ['paper_helix_rotors', 'helix_tuned'])
def test_closed_loop_fast_equals_reference(name):
    sc = load_scenario(CONFIG / f'{name}.yaml')
    ref, m_ref = run_closed_loop(sc, stages=build_stages(sc, fast=False))
    fast, m_fast = run_closed_loop(sc, stages=build_stages(sc, fast=True))
    tol = 1e-10
    if name == 'helix_tuned':
        # the reference's own sensitivity: one ulp in b(0)
        b0 = np.array(sc.sim.b0, dtype=float)
        b0[0] = np.nextafter(b0[0], 2.0)
        sc2 = replace(sc, sim=replace(sc.sim, b0=tuple(b0)))
        ulp, _ = run_closed_loop(sc2, stages=build_stages(sc2, fast=False))
        tol = max(tol, 2.0 * max(_scaled_error(ulp, ref).values()))
    err = _scaled_error(fast, ref)
    worst = max(err, key=err.get)
    assert err[worst] <= tol, f'{worst}: {err[worst]:.2e} > {tol:.2e}'
    assert np.array_equal(fast['saturated'], ref['saturated'])
    assert np.array_equal(fast['s_d_branch'], ref['s_d_branch'])
    for key, val in m_ref.items():
        if isinstance(val, float) and math.isfinite(val):
            assert m_fast[key] == pytest.approx(val, rel=1e-8, abs=1e-12), key
