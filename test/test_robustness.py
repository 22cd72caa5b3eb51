"""Robustness (issue 7): disturbances, model error, odometry noise and delay, rotor limits,
saturation and recovery — each on a short horizon, offline — and the report command.

The plant is the waypoint-flight vehicle hovering at [0, 0, -1] NED (config/
waypoint_flight.yaml), released 0.5 m away. Where physics gives the answer it is asserted:
eq. (17) has no integral term, so a constant force F leaves the steady offset b̃ = P⁻¹F,
and a plant heavier by Δm sags by Δm g/P.
"""
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from quad_geometric_control.core.plant import disturbances as dist
from quad_geometric_control.core.closed_loop import build_stages, run_closed_loop
from quad_geometric_control.core.guidance import Guidance, vehicle_accel_limit
from quad_geometric_control.core.params import ParameterError, read_param_file
from quad_geometric_control.core.so3 import is_rotation
from quad_geometric_control.core.trajectory import HoverTrajectory, WaypointTrajectory
from quad_geometric_control.core.types import FlatOutput, RigidBodyState
from quad_geometric_control.tools.experiments import robustness_report as rr

CONFIG = Path(__file__).resolve().parents[1] / 'config'
HOVER = np.array([0.0, 0.0, -1.0])
P_GAIN = 38.0          # config/waypoint_flight.yaml P_diag
MASS, G = 4.34, 9.81


def hover_groups(duration=5.0, start=(0.5, 0.0, -1.0)):
    from quad_geometric_control.core.params import validated_groups
    raw = read_param_file(CONFIG / 'waypoint_flight.yaml')
    raw['simulator'].update({'duration': duration, 'initial.position_ned': list(start)})
    return validated_groups(raw)


def fly(overrides=None, duration=5.0, start=(0.5, 0.0, -1.0), trajectory=None):
    sc = rr.case_scenario(hover_groups(duration, start), overrides or {})
    log, m = run_closed_loop(sc, stages=build_stages(sc, trajectory=trajectory))
    for k in ('b', 'v', 'R', 'Omega', 'rotor_speed', 'tau_cmd', 'f_cmd', 'Phi'):
        assert np.all(np.isfinite(log[k])), k
    return log, m


def err(log):
    return np.linalg.norm(log['pos_err'], axis=1)


def test_nominal_hover_converges():
    log, _ = fly()
    assert err(log)[-1] < 1e-3


@pytest.mark.parametrize('force', [[4.0, 2.0, 0.0], [0.0, -3.0, 2.0]])
def test_constant_wind_leaves_the_offset_P_inverse_F(force):
    # with the finite-difference Omega_d (eq. 45) the steady state is exactly P⁻¹F
    log, _ = fly({'disturbance.wind_force_ned': force, 'omega_d.method': 'finite_difference'},
                 duration=8.0)
    np.testing.assert_allclose(log['pos_err'][-1], np.array(force) / P_GAIN, atol=1e-4)
    assert err(log).max() < 0.6   # bounded: never beyond the initial 0.5 m + the offset


def test_constant_wind_biases_the_analytic_omega_d():
    """The analytic Ω_d differentiates φ̄_c along the *model* acceleration g e3 − (f/m) R e3,
    which under an unmodelled force F is −F/m instead of 0: a phantom Ω_d (~0.6 rad/s here)
    that the attitude loop tracks against, so the horizontal offset grows to ~1.8 P⁻¹F.
    Bounded, but larger than eq. (17) alone predicts (docs/robustness.md)."""
    force = np.array([4.0, 2.0, 0.0])
    log, _ = fly({'disturbance.wind_force_ned': force.tolist()}, duration=8.0)
    off = log['pos_err'][-1]
    ratio = np.linalg.norm(off[:2]) / np.linalg.norm(force[:2] / P_GAIN)
    assert 1.5 < ratio < 2.2
    assert np.linalg.norm(log['Omega_d'][-1]) > 0.3
    assert np.linalg.norm(log['v'][-1]) < 1e-3   # a steady state nonetheless


@pytest.mark.parametrize('scale', [1.2, 0.8])
def test_mass_mismatch_sags_by_delta_m_g_over_P(scale):
    log, _ = fly({'model_error.mass_scale': scale}, duration=6.0)
    offset = log['pos_err'][-1]
    expected = (scale - 1.0) * MASS * G / P_GAIN          # +: down (NED) when heavier
    np.testing.assert_allclose(offset, [0.0, 0.0, expected], atol=3e-3)


@pytest.mark.parametrize('scale', [1.2, 0.8])
def test_inertia_mismatch_still_converges(scale):
    log, _ = fly({'model_error.inertia_scale': [scale] * 3})
    assert err(log)[-1] < 2e-3
    assert np.degrees(log['Phi'][log['t'] >= 2.0].max()) < 0.5


def test_torque_disturbance_bounded_and_converges():
    log, _ = fly({'disturbance.torque_frd': [0.05, 0.05, 0.005]}, duration=6.0)
    assert err(log)[-1] < 0.02
    assert np.degrees(log['Phi'][log['t'] >= 2.0].max()) < 5.0


def test_gusts_bounded_and_deterministic_for_a_seed():
    ov = {'disturbance.gust_std_ned': [2.0, 2.0, 1.0], 'disturbance.seed': 7.0}
    log, _ = fly(ov, duration=6.0)
    after = log['t'] >= 2.0
    # the gust force is at most its bound; the quasi-static response P⁻¹ F stays below it
    gust = dist.GustField([2.0, 2.0, 1.0], 0.5, dist.make_generators(7)['gust'])
    assert err(log)[after].max() < np.linalg.norm(gust.bound) / P_GAIN + 0.05
    log2, _ = fly(ov, duration=6.0)
    np.testing.assert_array_equal(log['b'], log2['b'])
    log3, _ = fly({**ov, 'disturbance.seed': 8.0}, duration=6.0)
    assert np.abs(log3['b'] - log['b']).max() > 1e-4


def test_gust_field_has_the_requested_std_and_bound():
    g = dist.GustField([2.0, 1.0, 0.5], 0.5, np.random.default_rng(3))
    np.testing.assert_allclose(0.5 * np.sum(g.amp ** 2, axis=1), [4.0, 1.0, 0.25], rtol=1e-12)
    t = np.arange(0.0, 2000.0, 0.05)
    F = np.array([g(x) for x in t[::4]])
    np.testing.assert_allclose(F.std(axis=0), [2.0, 1.0, 0.5], rtol=0.15)
    assert np.all(np.abs(F) <= g.bound + 1e-12)
    # same seed, same field; the spectrum rolls off above the corner
    g2 = dist.GustField([2.0, 1.0, 0.5], 0.5, np.random.default_rng(3))
    np.testing.assert_array_equal(g(1.234), g2(1.234))
    hi = g.freq_hz > 2.0
    assert np.all(g.amp[hi] < g.amp[~hi].max())


def test_odometry_noise_bounded_and_converges():
    ov = {'odom_noise.position_std': 0.002, 'odom_noise.velocity_std': 0.01,
          'odom_noise.attitude_std': 0.002, 'odom_noise.rate_std': 0.01}
    log, m = fly(ov)
    half = log['t'] >= 2.5
    assert math.sqrt(np.mean(err(log)[half] ** 2)) < 0.01
    assert err(log)[-1] < 0.02


def test_noisy_attitude_is_a_rotation_and_noise_has_its_std():
    rng = np.random.default_rng(0)
    s = RigidBodyState(R=np.eye(3), b=np.zeros(3), v=np.zeros(3), Omega=np.zeros(3))
    samples = [dist.add_odometry_noise(s, rng, 0.01, 0.02, 0.03, 0.04) for _ in range(4000)]
    assert all(is_rotation(x.R) for x in samples)
    b = np.array([x.b for x in samples])
    W = np.array([x.Omega for x in samples])
    np.testing.assert_allclose(b.std(axis=0), 0.01, rtol=0.06)
    np.testing.assert_allclose(W.std(axis=0), 0.04, rtol=0.06)


@pytest.mark.parametrize('d', [1, 2])
def test_odometry_delay_returns_the_state_d_steps_back(d):
    cfg = dist.DisturbanceConfig(delay_steps=d)
    model = dist.OdometryModel(cfg, np.random.default_rng(0))
    states = [RigidBodyState(R=np.eye(3), b=np.array([k, 0.0, 0.0]), v=np.zeros(3),
                             Omega=np.zeros(3), t=0.01 * k) for k in range(6)]
    seen = [model.measure(s) for s in states]
    assert [x.b[0] for x in seen] == [max(k - d, 0) for k in range(6)]
    assert [x.t for x in seen] == [s.t for s in states]   # stamped now


@pytest.mark.parametrize('d', [1, 2])
def test_odometry_delay_closed_loop_converges(d):
    log, _ = fly({'odom_noise.delay_steps': float(d)})
    assert err(log)[-1] < 2e-3
    nominal, _ = fly()
    assert not np.array_equal(log['b'], nominal['b'])   # the delay is really applied


def test_delay_must_be_whole_steps():
    with pytest.raises(ParameterError, match='odom_noise.delay_steps'):
        rr.case_scenario(hover_groups(), {'odom_noise.delay_steps': 1.5})


def test_tight_rotor_limits_saturate_and_recover():
    # thrust/weight 1.32 and a 2 m step: the mixer saturates, the vehicle still arrives
    log, m = fly({'vehicle.rotor_speed_max': 750.0}, duration=8.0, start=(2.0, 0.0, -1.0))
    assert m['saturated_fraction'] > 0.0
    assert log['rotor_speed'].max() <= 750.0 + 1e-9
    assert err(log)[-1] < 2e-3


def test_weak_plant_rotors_unknown_to_the_mixer():
    log, _ = fly({'model_error.rotor_speed_max': 800.0}, duration=8.0, start=(2.0, 0.0, -1.0))
    assert err(log)[-1] < 2e-3


class StepReference:
    """Hover at a, then at b from t_step on: a reference step no vehicle can follow."""

    def __init__(self, a, b, t_step):
        self.a, self.b, self.t_step = HoverTrajectory(a), HoverTrajectory(b), t_step

    def sample(self, t):
        return (self.a if t < self.t_step else self.b).sample(t)


def test_reference_step_saturates_keeps_attitude_authority_and_recovers():
    traj = StepReference(HOVER, HOVER + [4.0, 3.0, -2.0], 1.0)
    log, m = fly(duration=9.0, start=tuple(HOVER), trajectory=traj)
    sat = log['saturated'] > 0
    assert sat[(log['t'] > 1.0) & (log['t'] < 3.0)].any()
    # roll/pitch first: where the mixer saturated, the roll/pitch torque it gave is the
    # commanded one in almost every step (yaw and collective thrust gave way)
    rp_kept = np.all(np.abs(log['tau_applied'][sat, :2] - log['tau_cmd'][sat, :2]) < 1e-6,
                     axis=1)
    assert rp_kept.mean() > 0.9
    t = log['t']
    assert log['b'][:, 2].max() <= HOVER[2] + 0.05     # never sinks below the start
    assert np.degrees(log['Phi'][t > 3.0].max()) < 2.0  # R_d jumps at the step, then tracked
    assert err(log)[-1] < 5e-3                        # recovered once the demand dropped
    assert not sat[log['t'] > 7.0].any()


def test_aggressive_timed_waypoints_flown_saturated_then_recover():
    pts = [HOVER, HOVER + [3.0, 0.0, 0.0], HOVER + [3.0, 3.0, -1.0], HOVER]
    traj = WaypointTrajectory([0.0, 0.8, 1.6, 2.4], pts)     # ~ 20 m/s² peaks
    assert traj.max_speed_accel()[1] > vehicle_accel_limit(100.0, MASS, G)
    log, m = fly(duration=8.0, start=tuple(HOVER), trajectory=traj)
    assert m['saturated_fraction'] > 0.0
    assert err(log)[-1] < 5e-3


def test_guidance_retimes_an_infeasible_a_max_and_says_why():
    a_veh = vehicle_accel_limit(100.0, MASS, G)
    assert a_veh == pytest.approx(0.7 * (100.0 / MASS - G))
    g = Guidance(HoverTrajectory(HOVER), v_max=20.0, a_max=30.0, a_vehicle=a_veh)
    traj = g.replan([HOVER + [5.0, 0.0, 0.0], HOVER + [5.0, 5.0, -2.0]], None, None, 0.0)
    assert g.retime_reason is not None and 'thrust' in g.retime_reason
    assert traj.max_speed_accel()[1] <= a_veh * 1.05
    # a feasible a_max is left alone
    g2 = Guidance(HoverTrajectory(HOVER), v_max=2.0, a_max=3.0, a_vehicle=a_veh)
    g2.replan([HOVER + [1.0, 0.0, 0.0]], None, None, 0.0)
    assert g2.retime_reason is None


def test_guidance_rejects_a_timed_plan_beyond_the_thrust():
    from quad_geometric_control.core.guidance import PlanRejected
    g = Guidance(HoverTrajectory(HOVER), v_max=50.0, a_max=100.0,
                 a_vehicle=vehicle_accel_limit(100.0, MASS, G))
    before = g.trajectory
    with pytest.raises(PlanRejected, match='thrust'):
        g.replan([HOVER + [3.0, 0.0, 0.0]], [0.8], None, 0.0)
    assert g.trajectory is before


def test_defaults_are_off_and_leave_the_run_unchanged():
    cfg = dist.config_from_flat(hover_groups()['simulator'])
    assert not cfg.active
    sc = rr.case_scenario(hover_groups(2.0), {})
    a, _ = run_closed_loop(sc)
    b, _ = run_closed_loop(sc, disturbance=lambda t, s: (np.zeros(3), np.zeros(3)))
    np.testing.assert_array_equal(a['b'], b['b'])


@pytest.mark.slow   # the robustness matrix
def test_report_quick_writes_the_table(tmp_path):
    assert rr.main(['--out', str(tmp_path), '--quick']) == 0
    md = (tmp_path / 'robustness.md').read_text()
    doc = json.loads((tmp_path / 'robustness.json').read_text())
    for c in rr.CASES:
        assert f'| {c.name} |' in md
    laws = doc['laws']
    assert len(doc['rows']) == len(rr.CASES) * len(laws) * 2
    ours = {(r['scenario'], r['case']): r for r in doc['rows'] if r['law'] == 'finite-time'}
    # nominal and the wind case on the waypoint course: the numbers physics predicts
    assert ours[('waypoints', 'nominal')]['max_pos_err_m'] < 0.02
    # the analytic Omega_d's wind bias (test_constant_wind_biases_the_analytic_omega_d)
    assert 1.5 < ours[('waypoints', 'wind')]['rms_pos_err_m'] / (math.hypot(4, 2) / P_GAIN) < 2.2
    for case in ('mass+20%', 'mass-20%'):
        assert ours[('waypoints', case)]['rms_pos_err_m'] == pytest.approx(
            0.2 * MASS * G / P_GAIN, rel=0.1)
    assert not any(r['diverged'] for r in ours.values())
    assert (tmp_path / 'rms_by_case.png').stat().st_size > 1000


def test_gain_search_cli_writes_its_table_and_rejects_bad_arguments(tmp_path, capsys):
    """``--motor-lag --search-tilt``: one set flown, its row in the table and the JSON;
    ``--search-tilt`` without ``--motor-lag`` and ``--samples 0`` are usage errors."""
    assert rr.main(['--out', str(tmp_path), '--motor-lag', '--search-tilt', '30',
                    '--samples', '1', '--seed', '3']) == 0
    doc = json.loads((tmp_path / 'gain_search.json').read_text())
    assert doc['tilt_deg'] == 30.0 and doc['samples'] == 1 and len(doc['rows']) == 1
    row = doc['rows'][0]
    assert f"| {row['peak_ratio']:.3f} |" in (tmp_path / 'gain_search.md').read_text()
    for bad in (['--search-tilt', '30'], ['--motor-lag', '--search-tilt', '30', '--samples', '0']):
        with pytest.raises(SystemExit) as exc:
            rr.main(['--out', str(tmp_path)] + bad)
        assert exc.value.code == 2
    err = capsys.readouterr().err
    assert '--search-tilt goes with --motor-lag' in err and '--samples must be >= 1' in err
