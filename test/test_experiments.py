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
from quad_geometric_control.tools.experiments import doa_study, matched_gains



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
