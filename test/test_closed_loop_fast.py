"""The fast closed loop (closed_loop.FastStages) against the stages called one by one and
against the reference forms.

``FastStages.control`` fuses guidance, position, eq. (32) and the mixer when the stages are
the laws' fast forms: the stages hand each other floats and the paper's helix is sampled on
floats. None of that may change a result: every output (reference, target, f, τ, mixer
result) must be *equal* (bit for bit up to the sign of a zero: the same float operations)
to calling ``trajectory.sample`` + ``with_heading``, ``position.update``,
``attitude.update`` and ``mixer.mix`` in sequence — over random states and every s_d and
Ω_d option, and across the trajectory's boundaries. A whole fast run of the paper's and
the tuned helix is replayed through the reference forms step by step, to the round-off
bound of each stage (test/roundoff.py; the fast forms' per-call agreement with their
reference forms is test/test_laws_*.py's). Also here: the whole-run logs of
``run_closed_loop`` against a plain re-implementation of its logging, the rotorpy helix
used by qgc-bench, and its "skipped" path.
"""
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import roundoff
from quad_geometric_control.core.closed_loop import (
    LOG_FIELDS, FastStages, Stages, build_stages, initial_state, run_closed_loop)
from quad_geometric_control.core.laws.attitude import (
    FastFiniteTimeAttitudeController, attitude_errors)
from quad_geometric_control.core.laws.lee import LEE_NOMINAL, LeeAttitudeController
from quad_geometric_control.core.laws.mixer import FastMixer, Mixer
from quad_geometric_control.core.laws.position import FastPositionController, PositionController
from quad_geometric_control.core.params import load_scenario
from quad_geometric_control.core.so3 import exp_so3, principal_angle
from quad_geometric_control.core.trajectory import CircleTrajectory, HelixTrajectory
from quad_geometric_control.core.types import RigidBodyState, with_heading

CONFIG = Path(__file__).resolve().parents[1] / 'config'


def _eq(a, b):
    """Equal values (arrays, floats, ints, None); -0.0 == 0.0 as for ==."""
    if a is None or b is None:
        return a is b
    return np.array_equal(np.asarray(a, float), np.asarray(b, float))


def _sequential(st, state):
    """Stages.control written as the separate stage calls (no fusion)."""
    ref = with_heading(st.trajectory.sample(state.t), st.default_yaw)
    target = st.position.update(state, ref)
    tau = st.attitude.update(state, target)
    return ref, target, target.f, tau, st.mixer.mix(target.f, tau)


def _assert_same(out_a, out_b):
    ref_a, tg_a, f_a, tau_a, mx_a = out_a
    ref_b, tg_b, f_b, tau_b, mx_b = out_b
    for k in ('t', 'b', 'v', 'a', 'j', 's', 'yaw', 'yaw_rate', 'yaw_acc'):
        assert _eq(getattr(ref_a, k), getattr(ref_b, k)), k
    for k in ('R_d', 'Omega_d', 'dOmega_d', 'phi_c', 'f', 't', 's_d_branch'):
        assert _eq(getattr(tg_a, k), getattr(tg_b, k)), k
    assert _eq(f_a, f_b) and _eq(tau_a, tau_b)
    for k in ('omega', 'omega_sq', 'f', 'tau', 'omega_sq_unsat'):
        assert _eq(getattr(mx_a, k), getattr(mx_b, k)), k
    assert mx_a.saturated == mx_b.saturated
    assert type(ref_a) is type(ref_b) and type(tg_a) is type(tg_b)


def _scenario(cfg, s_d, omega_d):
    sc = load_scenario(CONFIG / cfg)
    return replace(sc, position=replace(sc.position, s_d_method=s_d, omega_d_method=omega_d))


def _random_states(rng, n, t_max, att=1.2):
    for _ in range(n):
        yield RigidBodyState(R=exp_so3(rng.normal(size=3) * att),
                             b=rng.normal(size=3) * 0.8, v=rng.normal(size=3),
                             Omega=rng.normal(size=3) * 1.5, t=float(rng.uniform(0, t_max)))


@pytest.mark.parametrize('cfg', ['paper_helix.yaml', 'helix_tuned.yaml'])
@pytest.mark.parametrize('s_d', ['prop1', 'prop2', 'heading', 'body'])
@pytest.mark.parametrize('omega_d', ['analytic', 'finite_difference'])
def test_fused_step_equals_stage_calls(cfg, s_d, omega_d):
    sc = _scenario(cfg, s_d, omega_d)
    fused, seq = build_stages(sc), build_stages(sc)
    assert type(fused.trajectory) is HelixTrajectory
    rng = np.random.default_rng(7)
    switches = 0
    # time increasing (the finite difference keeps history) over random states
    states = sorted(_random_states(rng, 300, 3.0), key=lambda s: s.t)
    for s in states:
        _assert_same(fused.control(s), _sequential(seq, s))
        assert fused.position.branch == seq.position.branch
        switches = fused.position.switches
    assert switches == seq.position.switches


def test_fused_step_along_a_closed_loop_run_and_outside_the_helix_interval():
    sc = load_scenario(CONFIG / 'helix_tuned.yaml')
    traj = HelixTrajectory(yaw=None, t_start=0.2, t_end=0.6)  # held before 0.2, after 0.6
    fused, seq = build_stages(sc, trajectory=traj), build_stages(sc, trajectory=traj)
    state = initial_state(sc)
    for k in range(900):  # t = 0 … 0.9 s: before, inside and after [t_start, t_end]
        state = replace(state, t=k * sc.sim.h)
        a, b = fused.control(state), _sequential(seq, state)
        _assert_same(a, b)
        state = fused.plant.step(state, a[4].f, a[4].tau)
    assert math.isfinite(state.b.sum())


def test_helix_with_its_own_heading_and_other_trajectories_and_laws():
    sc = load_scenario(CONFIG / 'paper_helix.yaml')
    rng = np.random.default_rng(3)
    cases = [
        dict(trajectory=HelixTrajectory(yaw=0.4, center=(0.1, -0.2, 0.3))),
        dict(trajectory=CircleTrajectory(center=(0, 0, -1), radius=0.5, omega=1.0)),
        dict(attitude=LeeAttitudeController(sc.vehicle.J, LEE_NOMINAL)),  # not fused
    ]
    for kw in cases:
        fused, seq = build_stages(sc, **kw), build_stages(sc, **kw)
        if 'attitude' in kw:
            seq = replace(seq, attitude=LeeAttitudeController(sc.vehicle.J, LEE_NOMINAL))
        for s in sorted(_random_states(rng, 100, 4.0), key=lambda s: s.t):
            _assert_same(fused.control(s), _sequential(seq, s))


def test_fused_step_raises_the_reference_errors():
    sc = load_scenario(CONFIG / 'helix_tuned.yaml')
    st = build_stages(sc)
    good = initial_state(sc)
    with pytest.raises(ValueError, match=r'state\.Omega'):
        st.control(replace(good, Omega=np.array([0.0, math.nan, 0.0])))
    with pytest.raises(ValueError, match=r'state\.b'):
        st.control(replace(good, b=np.array([math.inf, 0.0, 0.0])))
    with pytest.raises(ValueError, match='t must be finite'):
        st.control(replace(good, t=math.nan))
    # the previous good state is kept: the next good call still equals a fresh stage set
    _assert_same(st.control(replace(good, t=0.01)),
                 _sequential(build_stages(sc), replace(good, t=0.01)))


def test_build_stages_selects_the_implementation():
    sc = load_scenario(CONFIG / 'paper_helix.yaml')
    fast, ref = build_stages(sc), build_stages(sc, fast=False)
    assert isinstance(fast, FastStages) and type(fast.position) is FastPositionController
    assert type(fast.attitude) is FastFiniteTimeAttitudeController
    assert type(fast.mixer) is FastMixer
    assert type(ref) is Stages and type(ref.position) is PositionController
    assert type(ref.mixer) is Mixer


@pytest.mark.parametrize('name', ['paper_helix', 'helix_tuned'])
def test_fast_closed_loop_replays_through_the_reference_forms(name):
    """Every step of a whole fast run, replayed through the reference stages from the
    run's own states (roundoff.replay_log): the same commands, decisions and next states
    to the round-off bound of each stage. (The paper's set, 5 s; the tuned one's first
    1.5 s at h = 1 ms: its transient, with the mixer saturating.)"""
    sc = load_scenario(CONFIG / f'{name}.yaml')
    if name == 'helix_tuned':
        sc = replace(sc, sim=replace(sc.sim, T=1.5))
    log, _ = run_closed_loop(sc, stages=build_stages(sc, fast=True))
    skipped = roundoff.replay_log(sc, log, build_stages(sc, fast=False), name)
    assert skipped <= 0.01 * len(log['t'])
    assert log['saturated'].mean() > (0.5 if name == 'paper_helix' else 0.01)


def _log_reference(sc):
    """run_closed_loop's log, written the way it was before the per-field row writes (a
    dict per step, dataclasses.replace, np.all(np.isfinite)) — the two must agree exactly."""
    st = build_stages(sc)
    N, h = sc.sim.steps, sc.sim.h
    log = {k: np.zeros((N + 1,) + s) for k, s in LOG_FIELDS.items()}
    state = initial_state(sc)
    for k in range(N + 1):
        state = replace(state, t=k * h)
        ref, target, f, tau, mix = st.control(state)
        Q, omega = attitude_errors(state.R, state.Omega, target.R_d, target.Omega_d)
        row = {'t': state.t, 'b': state.b, 'v': state.v, 'R': state.R, 'Omega': state.Omega,
               'b_d': ref.b, 'v_d': ref.v, 'a_d': ref.a, 'yaw_d': ref.yaw, 'R_d': target.R_d,
               'Omega_d': target.Omega_d, 'dOmega_d': target.dOmega_d, 'phi_c': target.phi_c,
               'f_cmd': f, 'tau_cmd': tau, 'f_applied': mix.f, 'tau_applied': mix.tau,
               'rotor_speed': mix.omega, 'omega_sq_unsat': mix.omega_sq_unsat,
               'saturated': float(mix.saturated), 'Phi': principal_angle(Q),
               'omega_err': omega, 'pos_err': state.b - ref.b, 'vel_err': state.v - ref.v,
               's_d_branch': target.s_d_branch}
        for name, val in row.items():
            log[name][k] = val
        if k == N:
            break
        state = st.plant.step(state, mix.f, mix.tau)
        assert np.all(np.isfinite(state.b)) and np.all(np.isfinite(state.R))
    return log


@pytest.mark.parametrize('cfg', ['paper_helix.yaml', 'helix_tuned.yaml'])
def test_run_closed_loop_log_is_unchanged(cfg):
    sc = load_scenario(CONFIG / cfg)
    sc = replace(sc, sim=replace(sc.sim, T=1.0))
    log, _ = run_closed_loop(sc)
    ref = _log_reference(sc)
    assert set(log) == set(ref)
    for name in LOG_FIELDS:
        assert log[name].shape == ref[name].shape
        assert np.array_equal(log[name], ref[name]), name


def test_run_closed_loop_still_stops_on_divergence():
    """A plant step that returns a non-finite position or attitude ends the run with
    FloatingPointError (the check on floats that replaced np.all(np.isfinite))."""
    sc = load_scenario(CONFIG / 'paper_helix.yaml')
    sc = replace(sc, sim=replace(sc.sim, T=0.5))
    for field in ('b', 'R'):
        st = build_stages(sc)
        lgvi = st.plant

        class Broken:
            def step(self, state, f, tau, **kw):
                nxt = lgvi.step(state, f, tau, **kw)
                if nxt.t < 0.105:
                    return nxt
                bad = getattr(nxt, field).copy()
                bad.flat[-1] = math.nan
                return replace(nxt, **{field: bad})
        st = replace(st, plant=Broken())
        with pytest.raises(FloatingPointError, match='diverged at t = 0.110'):
            run_closed_loop(sc, stages=st)


def test_rotorpy_helix_derivatives_are_consistent():
    """The helix qgc-bench flies with rotorpy: each derivative is the time derivative of the
    previous one (central differences) and it starts at the paper's b_d(0), z up."""
    from quad_geometric_control.tools.rotorpy_compare import helix_flat_output
    keys = ('x', 'x_dot', 'x_ddot', 'x_dddot', 'x_ddddot')
    d = 1e-5
    for t in (0.0, 0.37, 2.9):
        lo, hi = helix_flat_output(t - d), helix_flat_output(t + d)
        for k0, k1 in zip(keys, keys[1:]):
            num = (hi[k0] - lo[k0]) / (2 * d)
            assert np.allclose(num, helix_flat_output(t)[k1], rtol=0, atol=1e-6)
    assert np.allclose(helix_flat_output(0.0)['x'], [0.0, 0.6, 1.0])
    assert helix_flat_output(1.0)['x'][2] > helix_flat_output(0.0)['x'][2]  # climbing


def test_rotorpy_comparison_is_skipped_without_rotorpy(monkeypatch, capsys):
    from quad_geometric_control.tools import rotorpy_compare
    monkeypatch.setattr(rotorpy_compare, 'rotorpy_available', lambda: False)
    assert rotorpy_compare.compare(10) is None
    assert rotorpy_compare.main(['--steps', '10']) == 0
    assert 'skipped: pip install -r requirements-bench.txt' in capsys.readouterr().out


def test_ours_step_cost_flies_the_helix():
    from quad_geometric_control.tools.rotorpy_compare import ours_step_cost
    r = ours_step_cost(300)
    assert r['step_us'] > r['controller_us'] > 0 and r['plant_us'] > 0
    assert r['rms_pos_err_m'] < 0.5  # from 1.2 m off the reference, converging
