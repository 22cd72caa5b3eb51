"""core/fleet.py: every vehicle of a fleet run is the single-vehicle closed loop.

Each vehicle of a fleet run is replayed through the single-vehicle stages
(``closed_loop.build_stages(sc)``) from the fleet's own logged states, step by step: at
t_k the position stage gets the fleet's state of that vehicle and must give the fleet's
φ̄_c, f, R_d, Ω_d, Ω̇_d and s_d branch (and b − b_d, v − v_d); the attitude stage, given
that state and the fleet's target, the fleet's τ and Φ; the mixer, given the fleet's
(f, τ), its rotor speeds, wrench and saturation flag; and the plant step from that state
with the fleet's applied wrench, the fleet's next state — for each s_d
method (with hysteresis switches actually happening), both Ω_d methods, both LGVI methods,
both attitude laws (Lee with per-vehicle gains too), with the mixer saturating and with
several blocks per fleet.

Why replay: the closed loop amplifies round-off (the paper's set — ε = 0,
finite-difference Ω̇_d, saturated yaw — drifts from 1e-16 to ~1e-9 in a second), so
comparing two free runs needs a tolerance that depends on the horizon and on how the CPU
rounds (issue 14: a fixed 1e-9 failed on an AVX2 machine). Replayed, a difference cannot
grow: each step starts from the same state, and the allowed difference is the first-order
round-off bound of that one stage (test/roundoff.py) for those inputs. Decisions (s_d
branch, saturation, thrust clamps) must be equal except where the deciding quantity is
within its round-off bound of the threshold.
The SoA kernels' own paths (principal angle, rotation log, the LGVI step) are checked
against the scalar core functions at the end.
"""
from pathlib import Path

import numpy as np
import pytest

import roundoff
from quad_geometric_control.core.closed_loop import build_stages
from quad_geometric_control.core.fleet import BatchClosedLoop, BatchState
from quad_geometric_control.core.laws.lee import LEE_NOMINAL, LeeAttitudeController, LeeGains
from quad_geometric_control.core.lgvi import LGVI
from quad_geometric_control.core.params import (
    read_param_file, scenario_from_flat, validated_groups)
from quad_geometric_control.core.so3 import exp_so3, log_so3, principal_angle
from quad_geometric_control.core.soa import principal_angle_soa, rotation_log_soa
from quad_geometric_control.core.types import RigidBodyState

CONFIG = Path(__file__).resolve().parents[1] / 'config'
FIELDS = ('b', 'v', 'R', 'Omega', 'R_d', 'Omega_d', 'dOmega_d', 'phi_c', 'f_cmd', 'tau_cmd',
          'f_applied', 'tau_applied', 'rotor_speed', 'Phi', 'pos_err', 'vel_err',
          's_d_branch', 'saturated')
TWO_SAFETY = 2.0 * roundoff.SAFETY


def _scenario(name, **groups):
    raw = read_param_file(CONFIG / name)
    for grp, vals in groups.items():
        raw.setdefault(grp, {}).update(vals)
    return scenario_from_flat(validated_groups(raw), name=name)


def _states(sc, rng, n, att=1.0, pos=0.3, vel=0.3, rate=0.5, offset=(0.0, 0.0, 0.0)):
    R = np.array([exp_so3(rng.normal(size=3) * att) for _ in range(n)])
    b = sc.sim.b0 + np.asarray(offset) + rng.normal(size=(n, 3)) * pos
    return BatchState(R=R, b=b, v=rng.normal(size=(n, 3)) * vel,
                      Omega=rng.normal(size=(n, 3)) * rate)


def _replay(sc, res, i, law, lee_gains=LEE_NOMINAL):
    """Vehicle i of the fleet result ``res`` replayed through the single-vehicle stages
    (roundoff.replay_log). Returns the number of samples not compared."""
    att = LeeAttitudeController(sc.vehicle.J, lee_gains) if law == 'lee' else None
    return roundoff.replay_log(sc, {k: v[:, i] for k, v in res.log.items()},
                               build_stages(sc, attitude=att), f'vehicle {i}')


CASES = {
    # name: (config, overrides, law, steps, state options, fleet options)
    'paper: prop1, finite-difference, explicit': (
        'paper_helix.yaml', {}, 'finite_time', 100, {}, {}),
    'tuned: body s_d, analytic, implicit, h = 1 ms': (
        'helix_tuned.yaml', {}, 'finite_time', 300, {}, {}),
    'heading s_d, Lee law': (
        'waypoint_flight.yaml', {}, 'lee', 150, {}, {}),
    'prop1 switching (thrust beyond horizontal)': (
        'helix_tuned.yaml', {'position_control': {'s_d.method': 'prop1'}}, 'finite_time', 150,
        {'offset': (2.0, 0.5, -1.2), 'pos': 0.03, 'vel': 0.03, 'att': 0.3}, {}),
    'prop2 switching (54.7 deg tilt), blocks of 2': (
        'waypoint_flight.yaml', {'position_control': {'s_d.method': 'prop2'}}, 'finite_time',
        150, {'offset': (-0.6, 0.6, -0.6), 'pos': 0.4}, {'block': 2}),
    'prop2, finite-difference, Lee law': (
        'paper_helix.yaml', {'position_control': {'s_d.method': 'prop2'}}, 'lee', 150,
        {'pos': 0.5}, {}),
    'saturating mixer (large attitude errors)': (
        'waypoint_flight.yaml', {}, 'finite_time', 120, {'att': 2.5, 'rate': 2.0}, {}),
}


@pytest.mark.parametrize('case', sorted(CASES))
def test_fleet_equals_single_vehicle_step_by_step(case):
    cfg, over, law, steps, opts, run_opts = CASES[case]
    sc = _scenario(cfg, **over)
    n = 5
    st = _states(sc, np.random.default_rng(7), n, **opts)
    res = BatchClosedLoop(sc, n, attitude=law).run(st, steps, log_fields=FIELDS, **run_opts)
    assert not res.diverged.any()
    skipped = sum(_replay(sc, res, i, law) for i in range(n))
    assert skipped <= 0.01 * n * (steps + 1)
    # the per-vehicle summaries are the logged samples (the same numbers; ‖τ‖ summed in
    # another order: 3-term dot and a square root, 2u relative each way)
    assert np.array_equal(res.Phi0, res.log['Phi'][0])
    assert np.array_equal(res.Phi_final, res.log['Phi'][-1])
    norms = np.linalg.norm(res.log['tau_cmd'], axis=2).max(0)
    assert np.all(np.abs(res.max_tau_cmd - norms) <= TWO_SAFETY * 2.0 * roundoff.U * norms)
    branch = np.concatenate([np.zeros((1, n)), res.log['s_d_branch']])  # branch 0 before t_0
    assert np.array_equal(res.switches, np.sum(np.diff(branch, axis=0) != 0, axis=0))
    if 'switching' in case:
        assert res.switches.sum() > 0, 'the case must exercise the s_d hysteresis'
    if 'saturating' in case:
        assert res.log['saturated'].mean() > 0.2


def test_fleet_with_per_vehicle_lee_gains_equals_single_vehicles():
    """Per-vehicle (k_R, k_Ω) — how tools/experiments/matched_gains.py scans gains in one
    run — each vehicle as the single loop with its own LeeGains."""
    sc = _scenario('waypoint_flight.yaml')
    n = 4
    st = _states(sc, np.random.default_rng(9), n, att=1.5)
    scales = np.array([0.2, 1.0, 3.0, 12.0])
    kR0, kW0 = LEE_NOMINAL.diag()
    gains = (kR0[:, None] * scales, kW0[:, None] * np.sqrt(scales))
    res = BatchClosedLoop(sc, n, attitude='lee', lee_gains=gains).run(
        st, 120, log_fields=FIELDS, block=3)
    for i in range(n):
        g = LeeGains(tuple(gains[0][:, i]), tuple(gains[1][:, i]))
        assert _replay(sc, res, i, 'lee', g) <= 2


def test_bad_inputs_are_named():
    sc = _scenario('waypoint_flight.yaml')
    st = BatchState.from_scenario(sc, 3)
    with pytest.raises(ValueError, match='vehicles'):
        BatchClosedLoop(sc, 2).run(st, 2)
    bad = BatchState(R=st.R, b=st.b.copy(), v=st.v, Omega=st.Omega)
    bad.b[1, 0] = np.nan
    with pytest.raises(ValueError, match='finite'):
        BatchClosedLoop(sc, 3).run(bad, 2)
    with pytest.raises(ValueError, match='log_fields'):
        BatchClosedLoop(sc, 3).run(st, 2, log_fields=('nope',))
    with pytest.raises(ValueError, match='attitude'):
        BatchClosedLoop(sc, 3, attitude='pid')


@pytest.mark.parametrize('method', ['implicit', 'explicit'])
def test_soa_lgvi_step_equals_scalar_step(method):
    sc = _scenario('waypoint_flight.yaml', simulator={'integrator': method})
    rng = np.random.default_rng(11)
    n = 50
    st = _states(sc, rng, n, rate=3.0)
    f = rng.uniform(0.0, 100.0, n)
    tau = rng.normal(size=(n, 3)) * 2.0
    loop = BatchClosedLoop(sc, n)
    R, b, v, W, failed = loop._lgvi(np.transpose(st.R, (1, 2, 0)).copy(), st.b.T.copy(),
                                    st.v.T.copy(), st.Omega.T.copy(), f, tau.T.copy())
    assert not failed.any()
    plant = LGVI(sc.vehicle.mass, sc.vehicle.J, sc.sim.h, g=sc.vehicle.g, method=method)
    for i in range(n):
        s0 = RigidBodyState(R=st.R[i], b=st.b[i], v=st.v[i], Omega=st.Omega[i])
        s1 = plant.step(s0, f[i], tau[i])
        e = roundoff.lgvi_step_errors(plant, s0, s1, f[i], tau[i])
        for name, got in (('R', R[:, :, i]), ('Omega', W[:, i]), ('v', v[:, i]), ('b', b[:, i])):
            assert np.max(np.abs(getattr(s1, name) - got)) <= TWO_SAFETY * e[name], (i, name)


def test_soa_angle_and_log_match_scalar_everywhere():
    rng = np.random.default_rng(2)
    angles = np.concatenate([[0.0, 1e-12, 1e-7, 1e-3, 1.0, 3.0],
                             np.pi - np.array([1e-3, 1e-6, 1e-9, 0.0])])
    Rs = []
    for a in angles:
        ax = rng.normal(size=3)
        Rs.append(exp_so3(a * ax / np.linalg.norm(ax)))
    Rs += [exp_so3(rng.normal(size=3)) for _ in range(30)]
    M = np.transpose(np.array(Rs), (1, 2, 0))
    phi = principal_angle_soa(M)
    logs = rotation_log_soa(M)
    # Φ of the same exact R: roundoff.principal_angle_error. The log is ill-conditioned
    # near π (±axis·π), the rotation it gives is not: both forms go through a unit
    # quaternion (Shepperd, ≤ 16 roundings) and exp_so3 (≤ 10 operations, sin and cos)
    tol_phi = TWO_SAFETY * roundoff.principal_angle_error(0.0)
    tol_rot = TWO_SAFETY * (16.0 + 10.0 * roundoff.ULP_FN) * roundoff.U
    for i, R in enumerate(Rs):
        assert abs(phi[i] - principal_angle(R)) <= tol_phi
        assert np.max(np.abs(exp_so3(logs[:, i]) - exp_so3(log_so3(R)))) <= tol_rot


def test_rotation_log_small_angle_path_equals_general_path():
    """rotation_log_soa takes a shortcut when every rotation is in Shepperd's first case
    (tr R the largest diagonal sum); adding one rotation near π forces the general path,
    and the other vehicles' logs must not change."""
    rng = np.random.default_rng(8)
    small = [exp_so3(rng.normal(size=3) * s) for s in np.geomspace(1e-9, 1.5, 40)]
    M = np.transpose(np.array(small), (1, 2, 0))
    big = np.transpose(np.array(small + [exp_so3(np.array([3.1, 0.0, 0.0]))]), (1, 2, 0))
    fast, general = rotation_log_soa(M), rotation_log_soa(big)
    assert np.array_equal(fast, general[:, :40])
    # below 1.5 rad the log is well conditioned (κ = θ/sin θ ≤ 1.6): ≤ 4κ(16 + ULP_FN)u
    tol = TWO_SAFETY * 4.0 * 1.6 * (16.0 + roundoff.ULP_FN) * roundoff.U
    for i, R in enumerate(small):
        assert np.max(np.abs(fast[:, i] - log_so3(R))) <= tol
