"""core/batch.py: the fleet closed loop equals the single-vehicle path, vehicle by vehicle.

Every vehicle of a batch run is compared with core.closed_loop.run_closed_loop of a
scenario holding that vehicle's initial state, on every logged signal, to 1e-9 — for each
s_d method (with hysteresis switches actually happening), both Ω_d methods, both LGVI
methods, both attitude laws, and with the mixer saturating. The tolerance is 1e-9 relative
to the signal's scale (max(1, max |signal|)): torques reach 10²–10³ N·m with the
unregularised law. Horizons are short (0.6–1.5 s) because the paper's set (ε = 0,
finite-difference Ω̇_d, saturated yaw in every sample) amplifies round-off chaotically: the
two paths drift apart from 1e-16 to ~1e-9 in about a second, which is sensitivity of the
loop, not a difference of algorithm (the other sets stay at 1e-13). The SoA kernels (principal
angle, rotation log) are checked against the scalar core functions; the plant's (the LGVI step
and the rotor model) in test_lgvi.py and test_plant.py.
"""
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from quad_geometric_control.core.batch import (
    BatchClosedLoop, BatchState, principal_angle_soa, rotation_log_soa)
from quad_geometric_control.core.closed_loop import build_stages, run_closed_loop
from quad_geometric_control.core.lee_control import LEE_NOMINAL, LeeAttitudeController
from quad_geometric_control.core.params import (
    read_param_file, scenario_from_flat, validated_groups)
from quad_geometric_control.core.so3 import (
    exp_so3, log_so3, principal_angle, quat_wxyz_from_matrix)

CONFIG = Path(__file__).resolve().parents[1] / 'config'
FIELDS = ('b', 'v', 'R', 'Omega', 'R_d', 'Omega_d', 'dOmega_d', 'phi_c', 'f_cmd', 'tau_cmd',
          'f_applied', 'tau_applied', 'rotor_speed', 'Phi', 'pos_err', 'vel_err',
          's_d_branch', 'saturated')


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


def _single(sc, st, i, steps, law):
    sim = replace(sc.sim, T=steps * sc.sim.h, b0=st.b[i], v0=st.v[i], Omega0=st.Omega[i],
                  quat0_wxyz=quat_wxyz_from_matrix(st.R[i]))
    sci = replace(sc, sim=sim)
    att = LeeAttitudeController(sc.vehicle.J, LEE_NOMINAL) if law == 'lee' else None
    log, _ = run_closed_loop(sci, stages=build_stages(sci, attitude=att))
    return log


CASES = {
    # name: (config, overrides, law, steps, state options)
    'paper: prop1, finite-difference, explicit': (
        'paper_helix.yaml', {}, 'finite_time', 60, {}),
    'tuned: body s_d, analytic, implicit, h = 1 ms': (
        'helix_tuned.yaml', {}, 'finite_time', 200, {}),
    'heading s_d, Lee law': (
        'waypoint_flight.yaml', {}, 'lee', 150, {}),
    'prop1 switching (thrust beyond horizontal)': (
        'helix_tuned.yaml', {'position_control': {'s_d.method': 'prop1'}}, 'finite_time', 150,
        {'offset': (2.0, 0.5, -1.2), 'pos': 0.03, 'vel': 0.03, 'att': 0.3}),
    'prop2 switching (54.7 deg tilt)': (
        'waypoint_flight.yaml', {'position_control': {'s_d.method': 'prop2'}}, 'finite_time',
        150, {'offset': (-0.6, 0.6, -0.6), 'pos': 0.4}),
    'prop2, finite-difference, Lee law': (
        'paper_helix.yaml', {'position_control': {'s_d.method': 'prop2'}}, 'lee', 150,
        {'pos': 0.5}),
    'motor lag and rate limit, wind, gusts, model error': (
        'waypoint_flight.yaml',
        {'shared': {'vehicle.motor_time_constant': 0.03, 'vehicle.rotor_accel_max': 5000.0},
         'simulator': {'disturbance.wind_force_ned': [2.0, -1.0, 0.5],
                       'disturbance.gust_std_ned': [1.0, 1.0, 0.5], 'disturbance.seed': 2.0,
                       'model_error.mass_scale': 1.1, 'model_error.rotor_speed_max': 950.0}},
        'finite_time', 150, {}),
}


@pytest.mark.parametrize('case', sorted(CASES))
def test_batch_equals_single_vehicle(case):
    cfg, over, law, steps, opts = CASES[case]
    sc = _scenario(cfg, **over)
    st = _states(sc, np.random.default_rng(7), 5, **opts)
    res = BatchClosedLoop(sc, 5, attitude=law).run(st, steps, log_fields=FIELDS)
    worst = 0.0
    for i in range(st.n):
        log = _single(sc, st, i, steps, law)
        for name in FIELDS:
            ref = np.asarray(log[name], float)
            d = float(np.max(np.abs(ref - res.log[name][:, i])))
            scale = max(1.0, float(np.max(np.abs(ref))))
            assert d <= 1e-9 * scale, f'{case}: vehicle {i}, {name} differs by {d:.3e}'
            worst = max(worst, d)
    # the final states and the per-vehicle summaries agree with the logs
    assert np.allclose(res.Phi0, res.log['Phi'][0]) and np.allclose(res.Phi_final,
                                                                     res.log['Phi'][-1])
    assert np.allclose(res.max_tau_cmd, np.linalg.norm(res.log['tau_cmd'], axis=2).max(0))
    if 'switching' in case:
        assert res.switches.sum() > 0, 'the case must exercise the s_d hysteresis'
        assert np.any(res.log['s_d_branch'] == 1)
    assert not res.diverged.any()


def test_saturation_is_exercised_and_equal():
    """Large attitude errors: the priority mixer saturates, and still agrees per vehicle."""
    sc = _scenario('waypoint_flight.yaml')
    st = _states(sc, np.random.default_rng(3), 4, att=2.5, rate=2.0)
    res = BatchClosedLoop(sc, 4).run(st, 120, log_fields=FIELDS)
    assert res.log['saturated'].mean() > 0.2
    for i in range(st.n):
        log = _single(sc, st, i, 120, 'finite_time')
        for name in ('R', 'Omega', 'tau_applied', 'f_applied', 'rotor_speed'):
            assert np.max(np.abs(log[name] - res.log[name][:, i])) <= 1e-9, name


def test_blocks_do_not_change_results():
    sc = _scenario('helix_tuned.yaml', position_control={'s_d.method': 'prop2'})
    st = _states(sc, np.random.default_rng(5), 7, offset=(-0.6, 0.6, -0.6), pos=0.4)
    a = BatchClosedLoop(sc, 7).run(st, 80)
    b = BatchClosedLoop(sc, 7).run(st, 80, block=3)
    assert np.array_equal(a.switches, b.switches)
    for name in ('R', 'b', 'v', 'Omega'):
        assert np.max(np.abs(getattr(a.final, name) - getattr(b.final, name))) <= 1e-12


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
    for i, R in enumerate(Rs):
        assert abs(phi[i] - principal_angle(R)) < 1e-12
        ref = log_so3(R)
        # near π the log is ±axis·π: compare the rotations they give
        assert np.max(np.abs(exp_so3(logs[:, i]) - exp_so3(ref))) < 1e-12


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


# ------------------------------------------------------- the kernels' alternative paths
# Each kernel below has two ways to the same numbers, chosen by the data (how many vehicles
# saturate, use the fallback s_d, or have a small relative rotation). Both ways must give
# identical values, and both must agree with the scalar reference.

def test_mixer_whole_block_and_gathered_paths_are_identical():
    """Most vehicles saturating (whole-block path, no gathers) and few saturating (gathered
    path) give the same rotor speeds for the same wrench, and both equal Mixer.mix."""
    from quad_geometric_control.core.mixer import Mixer
    sc = _scenario('helix_tuned.yaml')
    rng = np.random.default_rng(21)
    m = 60
    f_sat = rng.uniform(0.0, 80.0, m)
    tau_sat = rng.normal(size=(3, m)) * np.array([[6.0], [6.0], [0.5]])
    few = 400  # padding of gentle hover wrenches
    f_pad = np.full(few, 42.0)
    tau_pad = rng.normal(size=(3, few)) * 1e-3
    w_whole, fa_w, ta_w, sat_w = BatchClosedLoop(sc, m)._mix(f_sat, tau_sat.copy())
    assert sat_w.mean() > 0.25, 'the whole-block path must be taken'
    loop_few = BatchClosedLoop(sc, m + few)
    w_g, fa_g, ta_g, sat_g = loop_few._mix(np.concatenate([f_sat, f_pad]),
                                           np.concatenate([tau_sat, tau_pad], axis=1))
    assert 0 < sat_g.mean() < 0.25, 'the gathered path must be taken'
    assert np.array_equal(sat_w, sat_g[:m])
    assert np.array_equal(w_whole, w_g[:, :m])
    assert np.array_equal(fa_w, fa_g[:m]) and np.array_equal(ta_w, ta_g[:, :m])
    ref = Mixer(sc.vehicle.rotor)
    for i in range(m + few):
        f_i = f_sat[i] if i < m else f_pad[i - m]
        t_i = tau_sat[:, i] if i < m else tau_pad[:, i - m]
        mx = ref.mix(f_i, t_i)
        assert mx.saturated == bool(sat_g[i])
        assert np.max(np.abs(mx.omega_sq - w_g[:, i])) <= 1e-9 * max(1.0, np.max(mx.omega_sq))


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
    for i, R in enumerate(small):
        assert np.max(np.abs(fast[:, i] - log_so3(R))) < 1e-12


def test_body_fallback_derivatives_sparse_and_dense_paths_agree():
    """ṡ_d, s̈_d of the 'body' s_d: when few vehicles are on the fallback branch only theirs
    are overwritten, when many are np.where selects; the values are the same."""
    sc = _scenario('helix_tuned.yaml')
    rng = np.random.default_rng(4)
    n = 40
    R = np.transpose(np.array([exp_so3(rng.normal(size=3)) for _ in range(n)]), (1, 2, 0))
    W = rng.normal(size=(3, n)) * 2.0
    loop = BatchClosedLoop(sc, n)
    loop._RW = (R, W)
    zero = np.zeros((3, n))
    sparse = np.zeros(n, dtype=bool)
    sparse[[3, 17]] = True
    dense = sparse | (np.arange(n) % 2 == 0)
    # copies: the kernel's results live in its scratch until its next call
    ds_s, dds_s = (x.copy() for x in loop._derivs(sparse, zero, zero, None))
    ds_d, dds_d = loop._derivs(dense, zero, zero, None)
    for i in range(n):
        if sparse[i] == dense[i]:
            assert np.array_equal(ds_s[:, i], ds_d[:, i])
            assert np.array_equal(dds_s[:, i], dds_d[:, i])
        e = np.eye(3)[1 if dense[i] else 0]
        # ṡ = R(Ω × e), s̈ = R(Ω × (Ω × e))
        Om = W[:, i]
        assert np.allclose(ds_d[:, i], R[:, :, i] @ np.cross(Om, e), atol=1e-14)
        assert np.allclose(dds_d[:, i], R[:, :, i] @ np.cross(Om, np.cross(Om, e)), atol=1e-13)
