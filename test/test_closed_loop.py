"""Closed-loop tests on the paper's helix (core/closed_loop.py with every core stage).

Asserted, each from a measured run with a small margin (numbers in docs/tuning.md):

* the paper scenario (config/paper_helix.yaml) converges in position, peaks at ≈ 50 N of
  thrust (NOTES.md item 11) and stays within the bounds the reproduction achieves; its
  attitude error does not settle because yaw saturates (NOTES.md item 14): eq. (44) asks
  for a negative ω̄² in nearly every sample after 1 s, none with c_τf = 0.016 m;
* the paper-literal options (finite-difference Ω_d, explicit F_k) against the better
  defaults (analytic Ω_d, implicit LGVI): analytic Ω_d removes the Ω̇_d spike, lowers the
  peak torque and the position error; the integrator barely matters under feedback;
* the tuned set (config/helix_tuned.yaml): every target met (s_d = body); with a fixed
  heading instead: sub-millimetre position error, thrust
  direction within 0.1° after ~0.5 s, roll/pitch and thrust delivered exactly after the
  first second — and the targets it misses, with their physical cause: the yaw torque the
  reference needs exceeds what the rotors give (a what-if with c_τf = 0.02 m meets them);
* the literal p = 0.75 variant runs and converges in position;
* the loop is deterministic and logs consistent signals.
"""
import math
from pathlib import Path

import numpy as np
import pytest

from quad_geometric_control.core.closed_loop import build_stages, run_closed_loop
from quad_geometric_control.core.laws.mixer import Mixer
from quad_geometric_control.core.params import (
    load_scenario, read_param_file, scenario_from_flat, validated_groups)

CONFIG = Path(__file__).resolve().parents[1] / 'config'
PAPER = CONFIG / 'paper_helix.yaml'
TUNED = CONFIG / 'helix_tuned.yaml'
P075 = CONFIG / 'paper_helix_p075.yaml'


def _scenario(path, **groups):
    raw = read_param_file(path)
    for grp, vals in groups.items():
        raw.setdefault(grp, {}).update(vals)
    return scenario_from_flat(validated_groups(raw), name=Path(path).stem)


def _tilt(log):
    """Angle between the thrust axis R e3 and its desired direction r3d = R_d e3 (rad)."""
    r3, r3d = log['R'][:, :, 2], log['R_d'][:, :, 2]
    return np.arctan2(np.linalg.norm(np.cross(r3, r3d), axis=1), np.sum(r3 * r3d, axis=1))


def _yaw_authority(mixer: Mixer, f: float) -> float:
    """Largest |τ3| the four rotors give at thrust f with no roll/pitch torque (N·m)."""
    res = mixer.mix(f, np.array([0.0, 0.0, 1e3]))
    return float(res.tau[2])


def _summary(sc, log, metrics):
    t = log['t']
    after1, after3 = t >= 1.0 - 1e-9, t >= 3.0 - 1e-9
    tilt = _tilt(log)
    rp_changed = np.any(np.abs(log['tau_cmd'][:, :2] - log['tau_applied'][:, :2]) > 1e-9, axis=1)
    J = sc.vehicle.J
    Wd, dWd = log['Omega_d'], log['dOmega_d']
    ff = dWd @ J.T + np.cross(Wd, Wd @ J.T)   # J Ω̇_d + Ω_d × JΩ_d: the feedforward of eq. (32)
    return dict(
        pos_final=metrics['final_position_error_m'], pos_rms=metrics['rms_position_error_m'],
        phi_after1=math.degrees(np.max(log['Phi'][after1])),
        phi_after3=math.degrees(np.max(log['Phi'][after3])),
        tilt_after1=math.degrees(np.max(tilt[after1])),
        f_max=metrics['max_thrust_N'], f_min=float(np.min(log['f_cmd'])),
        f_applied_max=metrics['max_thrust_applied_N'],
        tau_max=metrics['max_torque_Nm'], tau_applied_max=metrics['max_torque_applied_Nm'],
        rp_changed_after1=float(np.mean(rp_changed[after1])),
        rp_changed_first=float(np.mean(rp_changed[~after1])),
        f_changed_after1=float(np.mean(np.abs(log['f_cmd'] - log['f_applied'])[after1] > 1e-9)),
        infeasible_after1=float(np.mean(np.any(log['omega_sq_unsat'][after1] < 0.0, axis=1))),
        yaw_applied_max_after1=float(np.max(np.abs(log['tau_applied'][after1][:, 2]))),
        yaw_ff_max_after1=float(np.max(np.abs(ff[after1][:, 2]))),
        dOmega_d_max=float(np.max(np.abs(dWd))),
        tilt=tilt)


@pytest.fixture(scope='module')
def paper_run():
    sc = load_scenario(PAPER)
    log, metrics = run_closed_loop(sc)
    return sc, log, metrics, _summary(sc, log, metrics)


@pytest.fixture(scope='module')
def tuned_run():
    sc = load_scenario(TUNED)
    log, metrics = run_closed_loop(sc)
    return sc, log, metrics, _summary(sc, log, metrics)


# ------------------------------------------------------------------ paper scenario
def test_paper_scenario_converges_with_the_papers_thrust(paper_run):
    sc, log, metrics, s = paper_run
    err = np.linalg.norm(log['pos_err'], axis=1)
    assert err[0] == pytest.approx(math.hypot(1.0, 0.6), rel=1e-12)   # b(0) − b_d(0)
    assert s['pos_final'] < 0.011                    # measured 9.7 mm
    assert s['pos_rms'] < 0.0125                     # 11.1 mm over t ≥ 2.5 s
    assert metrics['t_position_1cm_s'] is not None and metrics['t_position_1cm_s'] < 5.0
    # NOTES.md item 11: peak thrust about 50 N ("less than 50 N" in the paper), well above 0
    assert 49.5 < s['f_max'] < 50.5                  # measured 50.02 N
    assert s['f_min'] > 30.0
    assert s['tau_max'] < 9.6                        # measured 9.12 N·m (at t = 0)
    rotor = sc.vehicle.rotor
    assert s['f_applied_max'] <= rotor.thrust_max and s['tau_applied_max'] < 9.0


def test_paper_scenario_attitude_is_limited_by_yaw_authority(paper_run):
    """NOTES.md item 14: with c_τf = 8.004e-4 m the law's yaw demand is infeasible after
    1 s in nearly every sample, the mixer keeps roll/pitch and thrust, and Φ (which
    includes yaw) stays at degrees; the thrust direction is tracked to ~2°."""
    sc, log, metrics, s = paper_run
    assert s['infeasible_after1'] > 0.95             # measured 0.985 (NOTES says ~87 %)
    assert s['rp_changed_after1'] == 0.0 and s['f_changed_after1'] == 0.0
    assert s['yaw_applied_max_after1'] < 0.04        # all the yaw the rotors have
    assert metrics['t_attitude_0p1deg_s'] is None
    assert 15.0 < s['phi_after1'] < 21.0             # measured 19.8°
    assert s['phi_after3'] < 13.5                    # 12.7°
    assert s['tilt_after1'] < 2.3                    # 2.08°
    # the cause: with 20× the rotor drag (c_τf = 0.016 m) nothing is infeasible after 1 s
    sc2 = _scenario(PAPER, shared={'vehicle.c_tauf': 0.016})
    log2, metrics2 = run_closed_loop(sc2)
    s2 = _summary(sc2, log2, metrics2)
    assert s2['infeasible_after1'] == 0.0
    assert s2['phi_after3'] < 1.3 and s2['phi_after3'] < 0.1 * s['phi_after3']


@pytest.fixture(scope='module')
def option_runs():
    out = {}
    for integ in ('explicit', 'implicit'):
        for om in ('finite_difference', 'analytic'):
            sc = _scenario(PAPER, position_control={'omega_d.method': om},
                           simulator={'integrator': integ})
            log, metrics = run_closed_loop(sc)
            out[integ, om] = _summary(sc, log, metrics)
    return out


def test_analytic_Omega_d_beats_the_papers_finite_difference(option_runs):
    """The finite difference lags R_d by h/2 and its Ω̇_d, a second difference, carries a
    spike at every kink of R_d(t_k); the analytic derivatives have neither."""
    for integ in ('explicit', 'implicit'):
        fd, an = option_runs[integ, 'finite_difference'], option_runs[integ, 'analytic']
        assert an['dOmega_d_max'] < 0.5 * fd['dOmega_d_max']      # 26.5 vs 82.9 rad/s²
        assert an['tau_max'] < 0.75 * fd['tau_max']                # 5.87 vs 9.12 N·m
        assert an['pos_final'] < 0.85 * fd['pos_final']            # 7.7 vs 9.7 mm
        assert an['pos_rms'] < 0.85 * fd['pos_rms']                # 8.8 vs 11.1 mm


def test_integrator_choice_barely_matters_under_feedback(option_runs):
    """The explicit F_k drifts in energy open loop (NOTES item 10); in closed loop over
    5 s the feedback absorbs it: position and attitude differ by a few per cent."""
    for om in ('finite_difference', 'analytic'):
        ex, im = option_runs['explicit', om], option_runs['implicit', om]
        assert abs(ex['pos_final'] - im['pos_final']) < 0.05 * im['pos_final']
        assert abs(ex['phi_after1'] - im['phi_after1']) < 0.05 * im['phi_after1']
        assert ex['f_max'] == pytest.approx(im['f_max'], rel=1e-3)


def test_paper_p075_literal_runs_and_converges_in_position():
    sc = load_scenario(P075)
    assert sc.attitude.p == 0.75 and sc.attitude.a == pytest.approx(-1.0 / 3.0)
    log, metrics = run_closed_loop(sc)
    s = _summary(sc, log, metrics)
    assert np.all(np.isfinite(log['tau_cmd']))
    assert s['pos_final'] < 0.008                   # measured 7.1 mm
    assert 49.5 < s['f_max'] < 50.5
    # (sᵀs)^{1/3} grows the law instead of shrinking it: a 60 N·m demand at t = 0
    assert s['tau_max'] > 50.0


# ------------------------------------------------------------------ tuned set
def test_tuned_set_meets_every_target(tuned_run):
    """config/helix_tuned.yaml: Φ < 0.1° within 1 s and staying there, final position
    error < 1 mm, thrust and torque within what the four rotors give after the first
    second (no saturation, eq. 44 feasible)."""
    sc, log, metrics, s = tuned_run
    assert sc.sim.h == 0.001 and sc.position.s_d_method == 'body'
    assert sc.position.omega_d_method == 'analytic' and sc.sim.integrator == 'implicit'
    assert 1.0 < sc.attitude.p < 2.0
    assert metrics['t_attitude_0p1deg_s'] is not None
    assert metrics['t_attitude_0p1deg_s'] < 0.5                      # measured 0.338 s
    assert metrics['max_attitude_error_after_transient_deg'] < 0.03  # 0.016°
    assert s['pos_final'] < 0.00075                                  # 0.63 mm
    assert s['pos_rms'] < 0.001                                      # 0.93 mm
    after1 = log['t'] >= 1.0
    rotor = sc.vehicle.rotor
    assert np.mean(log['saturated'][after1]) == 0.0
    assert log['omega_sq_unsat'][after1].min() >= rotor.omega_min ** 2
    assert log['omega_sq_unsat'][after1].max() <= rotor.omega_max ** 2
    assert s['rp_changed_first'] < 0.06                              # only the first 50 ms
    assert 49.5 < s['f_max'] < 50.5 and s['f_min'] > 30.0
    assert rotor.thrust_min <= s['f_applied_max'] <= rotor.thrust_max
    assert np.max(np.linalg.norm(log['tau_cmd'][after1], axis=1)) < 0.5   # 0.38 N·m


def test_a_fixed_heading_misses_the_attitude_target_because_of_yaw():
    """Why the tuned set keeps the vehicle's own heading (docs/tuning.md): with a fixed
    desired heading the yaw torque the reference needs (its feedforward alone, ~0.32 N·m)
    is ~8× what four rotors with c_τf = 8.004e-4 m give (~0.04 N·m): yaw lags, Φ stays at
    degrees, the yaw channel is saturated after 1 s and eq. (44) is infeasible in command."""
    sc = _scenario(TUNED, position_control={'s_d.method': 'heading'},
                   attitude_control={'kappa': 0.1})
    log, metrics = run_closed_loop(sc)
    s = _summary(sc, log, metrics)
    mixer = Mixer(sc.vehicle.rotor)
    authority = _yaw_authority(mixer, float(np.max(log['f_cmd'][log['t'] >= 1.0])))
    assert 0.03 < authority < 0.045
    assert s['yaw_ff_max_after1'] > 7.0 * authority
    assert s['yaw_applied_max_after1'] <= authority * (1 + 1e-9)
    assert metrics['t_attitude_0p1deg_s'] is None                      # target missed
    assert s['phi_after1'] < 12.5 and s['phi_after3'] < 5.0           # 11.9°, 4.67°
    assert s['infeasible_after1'] > 0.95
    assert s['pos_final'] < 0.00090                                   # position still fine
    # with yaw authority (c_τf = 0.02 m, a what-if) the same gains settle Φ
    sc2 = _scenario(TUNED, shared={'vehicle.c_tauf': 0.02},
                    position_control={'s_d.method': 'heading'}, attitude_control={'kappa': 0.1})
    log2, metrics2 = run_closed_loop(sc2)
    s2 = _summary(sc2, log2, metrics2)
    assert s2['infeasible_after1'] == 0.0 and s2['rp_changed_after1'] == 0.0
    assert s2['phi_after3'] < 0.1                                      # 0.090°
    assert metrics2['t_attitude_0p1deg_s'] is not None and metrics2['t_attitude_0p1deg_s'] < 3.0


def test_tuned_set_improves_on_the_paper_set(paper_run, tuned_run):
    p, t = paper_run[3], tuned_run[3]
    assert t['pos_final'] < 0.1 * p['pos_final']          # 0.63 vs 9.7 mm
    assert t['tilt_after1'] < 0.02 * p['tilt_after1']     # 0.016° vs 2.08°
    assert t['phi_after3'] < 0.01 * p['phi_after3']       # 0.016° vs 12.7°
    assert t['f_max'] == pytest.approx(p['f_max'], abs=0.5)


# ------------------------------------------------------------------ the loop itself
def test_closed_loop_is_deterministic_and_logs_consistent_signals(paper_run):
    sc, log, metrics, _ = paper_run
    log2, metrics2 = run_closed_loop(sc, stages=build_stages(sc))
    for k in ('b', 'R', 'tau_cmd', 'rotor_speed'):
        np.testing.assert_array_equal(log[k], log2[k])
    assert metrics2 == metrics
    N = sc.sim.steps
    assert log['t'].shape == (N + 1,) and log['t'][-1] == pytest.approx(sc.sim.T)
    np.testing.assert_allclose(log['pos_err'], log['b'] - log['b_d'], atol=0)
    # R stays on SO(3) through 500 steps without re-projection
    RtR = np.einsum('kji,kjl->kil', log['R'], log['R'])
    assert np.max(np.abs(RtR - np.eye(3))) < 1e-12
    # the mixer's output is the wrench the plant received: K ω̄² = (f, τ) applied
    mixer = Mixer(sc.vehicle.rotor)
    u = log['rotor_speed'] ** 2 @ mixer.K.T
    np.testing.assert_allclose(u[:, 0], log['f_applied'], rtol=1e-12)
    np.testing.assert_allclose(u[:, 1:], log['tau_applied'], atol=1e-10)
