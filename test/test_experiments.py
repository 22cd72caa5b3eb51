"""The experiments of tools/experiments/: matched Lee gains, qgc-doa and qgc-compare.

* gains matched to the finite-time law's peak torque do match it, on the damping-ratio curve;
* the study's attitude samples are Haar-uniform, with the near-180° stratum;
* ``qgc-doa`` on a small N: our law converges from every initial error below 179° —
  hover reference, config/waypoint_flight.yaml gains (κ = 2, p = 1.1, k_p = 4.5,
  L_Ω = 3.5 I, heading s_d, h = 0.01 s), c_τf = 0.016 m, horizon 10 s, converged =
  Φ < 1° and ‖b̃‖ < 5 cm from some t_c ≤ 9 s on; it also converges within 0.1° of 180°.
"""
import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from quad_geometric_control.core.laws.lee import LEE_NOMINAL
from quad_geometric_control.tools.experiments import doa_study, flip_reach, matched_gains, motor_lag



def test_matched_gains_give_the_same_peak_torque():
    sc = doa_study.study_scenario(horizon=3.0)
    gains, info = matched_gains.matched_lee_gains(sc)
    assert info['peak_torque_lee_Nm'] == pytest.approx(info['peak_torque_finite_time_Nm'],
                                                       rel=0.01)
    kR, kW = gains.diag()
    kR0, kW0 = LEE_NOMINAL.diag()
    # on the constant-damping-ratio curve k_Omega / sqrt(k_R) = const
    assert np.allclose(kW / np.sqrt(kR), kW0 / np.sqrt(kR0))
    assert info['scale'] != pytest.approx(1.0, abs=0.05)  # matching did something


def test_attitude_samples_are_haar_uniform():
    ic = doa_study.sample_initial_conditions(np.random.default_rng(9), 40000, near_pi=0.0)
    ang = np.radians(ic['angle_deg'])
    # Haar measure on SO(3): P(Φ ≤ θ) = (θ − sin θ)/π
    for th in (0.5, math.pi / 2, 2.5, 3.0):
        assert np.mean(ang <= th) == pytest.approx((th - math.sin(th)) / math.pi, abs=0.01)
    assert np.allclose(np.einsum('nij,nkj->nik', ic['Q0'], ic['Q0']), np.eye(3), atol=1e-12)
    rv = Rotation.from_matrix(ic['Q0']).as_rotvec()
    assert np.allclose(np.mean(rv / np.linalg.norm(rv, axis=1)[:, None], axis=0), 0, atol=0.02)
    near = doa_study.sample_initial_conditions(np.random.default_rng(9), 1000, near_pi=0.1)
    assert np.sum(near['angle_deg'] > 179.9) >= 100
    same = doa_study.sample_initial_conditions(np.random.default_rng(9), 1000, near_pi=0.1)
    assert np.array_equal(same['Q0'], near['Q0']) and np.array_equal(same['db'], near['db'])


@pytest.mark.slow   # a domain-of-attraction study
def test_doa_command_small_n(tmp_path):
    rc = doa_study.main(['--n', '96', '--seed', '0', '--out', str(tmp_path), '--horizon', '10'])
    assert rc == 0
    doc = json.loads((tmp_path / 'doa.json').read_text())
    assert (tmp_path / 'doa.png').stat().st_size > 10000
    ft = doc['laws']['finite_time']
    assert ft['fraction_converged_phi0_below_179deg'] == 1.0
    near = [b for b in ft['by_initial_error'] if b['phi0_deg'][0] == 179.9][0]
    assert near['n'] >= 4 and near['fraction_converged'] == 1.0
    assert ft['n_diverged'] == 0
    assert ft['convergence_time_s']['max'] <= 9.0
    # the samples did start far away: Φ(0) spans up to within 0.1° of 180°
    assert doc['initial_error_deg']['max'] > 179.9
    lee = doc['laws']['lee']
    assert 0.0 < lee['fraction_converged'] <= 1.0
    assert doc['lee_gains_matched']['peak_torque_lee_Nm'] == pytest.approx(
        doc['lee_gains_matched']['peak_torque_finite_time_Nm'], rel=0.01)


def test_compare_courses_waypoints_converted_to_ned():
    from quad_geometric_control.core.trajectory import trajectory_from_config
    from quad_geometric_control.tools.experiments import compare_laws

    cs = compare_laws.courses()
    assert list(cs) == ['helix (paper gains)', 'helix (tuned)', 'waypoint course']
    wp = cs['waypoint course']
    pts = np.asarray(wp.trajectory['points'])
    # from the hover point (NED z = -1), then waypoints_square.yaml's ENU [1, 0, 1.5] →
    # NED [0, 1, -1.5] …, ending back above the origin
    assert np.allclose(pts[0], [0.0, 0.0, -1.0]) and np.allclose(pts[1], [0.0, 1.0, -1.5])
    traj = trajectory_from_config(wp.trajectory)
    assert wp.sim.T >= traj.t_end + 3.0
    assert np.allclose(traj.sample(traj.t_end).b, [0.0, 0.0, -1.0])


# ------------------------------------------------------------------ motor-lag sweep
def test_motor_lag_starts_are_one_metre_off_tilted_and_at_rest():
    sc = motor_lag.lag_scenario('waypoint_flight.yaml', 0.02)
    assert sc.vehicle.actuators == 'rotors' and sc.vehicle.motor_time_constant == 0.02
    st = motor_lag.start_states(sc, 60.0)
    assert st.n == 56
    b_d0 = np.asarray(sc.sim.b0, float)  # waypoint_flight: the hover point is the start
    assert np.allclose(np.linalg.norm(st.b - b_d0, axis=1), motor_lag.OFFSET_M, atol=1e-12)
    # b3 is 60 degrees from the vertical for every start, R a rotation
    assert np.allclose(st.R[:, 2, 2], math.cos(math.radians(60.0)), atol=1e-12)
    assert np.allclose(np.einsum('nji,njk->nik', st.R, st.R), np.eye(3), atol=1e-12)
    assert not st.v.any() and not st.Omega.any()


def test_motor_lag_sweep_row_and_table():
    """waypoint_flight's gains with a 20 ms motor lag from the 56 starts tilted 60 deg: no
    divergence, the peak excursion within 1.5x the initial 1 m, back on the hover point
    (docs/plant.md table: 1.24x, 1.6e-5 m), and the table marks a failing row."""
    sc = motor_lag.lag_scenario('waypoint_flight.yaml', 0.02)
    row = motor_lag.fly(sc, motor_lag.start_states(sc, 60.0))
    assert row['diverged'] == 0
    assert 1.0 <= row['peak_ratio'] <= motor_lag.PEAK_RATIO_MAX
    assert row['final_m'] < 1e-3
    good = {'config': 'a.yaml', 'tilt_deg': 30.0, 'tau_m_s': 0.0, 'peak_ratio': 1.1,
            'phi_after_deg': 0.5, 'final_m': 1e-4, 'diverged': 0, 'starts': 56}
    bad = dict(good, tau_m_s=0.05, phi_after_deg=3.0)
    for r in (good, bad):
        r['pass'] = motor_lag.passes(r)
    assert good['pass'] and not bad['pass']
    table = motor_lag.markdown_table([good, bad])
    assert '| a | tilted 30° | 1.10×, 0.5°, 0.0001 m | **fail** 1.10×, 3°, 0.0001 m |' in table


@pytest.mark.parametrize('tilt', [30.0, 60.0])
def test_the_lag_gain_set_meets_the_requirement_with_a_50_ms_motor_lag(tilt):
    """config/waypoint_flight_lag.yaml with τ_m = 50 ms (the sweep's hardest column) from the
    56 starts tilted 30° and 60°: no divergence, peak ≤ 1.5 × the initial 1 m, Φ < 1° from
    3 s on (docs/plant.md: 1.09× / 0.044° and 1.35× / 0.54°). The runs are deterministic to
    round-off (one batch, fixed starts); the margins to the requirement (0.15× and 0.46° at
    60°) are orders above what a CPU's or numpy's round-off moves a converging run."""
    sc = motor_lag.lag_scenario('waypoint_flight_lag.yaml', 0.05)
    row = motor_lag.fly(sc, motor_lag.start_states(sc, tilt))
    row['pass'] = motor_lag.passes(row)
    assert row['pass'], row
    assert row['final_m'] < 1e-3, row


def test_gain_search_flies_the_sets_it_reports_best_first():
    """Two random sets from the 30° starts: each within SEARCH_SPACE, best (smallest peak)
    first, the same sets for the same seed, and a reported row is what motor_lag.fly gives
    for its gains (the search flies what it says)."""
    rows = motor_lag.gain_search('waypoint_flight_lag.yaml', 0.0, 30.0, samples=2, seed=7)
    assert len(rows) == 2 and rows[0]['peak_ratio'] <= rows[1]['peak_ratio']
    for r in rows:
        for name, (lo, hi, _) in motor_lag.SEARCH_SPACE.items():
            assert lo <= r['gains'][name] <= hi
    again = motor_lag.gain_search('waypoint_flight_lag.yaml', 0.0, 30.0, samples=2, seed=7)
    assert [r['gains'] for r in again] == [r['gains'] for r in rows]
    best = rows[0]
    sc = motor_lag.lag_case(motor_lag.config_groups('waypoint_flight_lag.yaml'), 0.0,
                            motor_lag.search_overrides(best['gains']))
    assert sc.attitude.k_p == best['gains']['k_p']
    assert motor_lag.fly(sc, motor_lag.start_states(sc, 30.0))['peak_ratio'] == best['peak_ratio']


# ------------------------------------------------------------------ flip reach (120° starts)
@pytest.mark.slow
def test_a_flip_from_120_deg_within_the_bound_exists():
    """The worst 120° start of the motor-lag sweep is not beyond the vehicle: a roll-plane
    manoeuvre within the rotor band (instantaneous rotors) ends at rest and level with a
    peak error under the 1.5 m bound; re-simulated here from its thrusts. The peak cannot be
    below the initial 1 m (the vehicle starts at rest)."""
    veh = flip_reach.vehicle()
    r = flip_reach.best_flip(120.0, 1.6, intervals=12, trials=4, maxiter=300)
    assert r['success']
    u = r['u']
    assert np.all(u[:, :2] >= veh['f_min'] - 1e-9) and np.all(u[:, :2] <= veh['f_max'] + 1e-9)
    s = flip_reach.simulate(u, veh, math.radians(120.0), 1.6)
    e = np.hypot(s[:, 0], s[:, 1])
    assert e.max() == pytest.approx(r['peak_m'], abs=1e-12)
    assert 1.0 <= e.max() < motor_lag.PEAK_RATIO_MAX * motor_lag.OFFSET_M
    assert np.abs(s[-1, 2:4]).max() < 1e-4 and abs(s[-1, 5]) < 1e-4      # at rest
    assert abs(math.remainder(s[-1, 4], 2 * math.pi)) < 1e-4              # level
