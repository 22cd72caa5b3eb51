"""The one plant (core/plant): rotor model and motor dynamics, Plant, and its batched twin.

Physics checked: the first-order motor lag (with and without a rate limit) is integrated
exactly over a step — against a tight solve_ivp reference, and by the semigroup property
(two half steps are one step); the state stays in the speed band and within the rate limit;
instantaneous rotors give the wrench K ω̄² to the last bit (what the mixer produced); the
rotor speeds and ⟨ω̄²⟩ drive the wrench through eq. (44)'s matrix; ideal actuators apply
(f, τ) exactly; the batched twin equals the single plant vehicle by vehicle, with and
without motor lag, rate limit and disturbances; bad commands are rejected by name.
"""
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from quad_geometric_control.core.soa import Scratch
from quad_geometric_control.core.laws.mixer import Mixer, RotorParams, mixer_matrix
from quad_geometric_control.core.params import (
    ParameterError, read_param_file, scenario_from_flat, validated_groups)
from quad_geometric_control.core.plant import disturbances as dist
from quad_geometric_control.core.plant.lgvi import LGVI
from quad_geometric_control.core.plant.rotors import RotorModel, lag_step
from quad_geometric_control.core.plant.vehicle import BatchPlant, Plant
from quad_geometric_control.core.so3 import exp_so3
from quad_geometric_control.core.types import RigidBodyState

CONFIG = Path(__file__).resolve().parents[1] / 'config'
ROTOR = RotorParams()
MASS, J, H, G = 4.34, np.diag([0.0820, 0.0845, 0.1377]), 0.01, 9.81


def _lag_reference(w0, c, h, tau_m, a_max):
    """solve_ivp of τ ω̇ = c − ω with |ω̇| ≤ a (and ∫ω²), tight tolerances. Without a lag
    (τ = 0) the ramp ends where ω reaches c (an event), and ω = c holds from there."""
    def rhs(_, y):
        rate = (c - y[0]) / tau_m if tau_m > 0 else math.copysign(a_max, c - y[0])
        rate = max(-a_max, min(a_max, rate))
        return [rate, y[0] * y[0]]

    def reached(_, y):
        return y[0] - c
    reached.terminal = True
    sol = solve_ivp(rhs, (0.0, h), [w0, 0.0], method='DOP853', rtol=1e-12, atol=1e-12,
                    max_step=h / 200, events=reached if tau_m == 0 else None)
    w, integral = sol.y[0, -1], sol.y[1, -1]
    if tau_m == 0 and sol.t[-1] < h:
        w, integral = c, integral + c * c * (h - sol.t[-1])
    return w, integral


# ----------------------------------------------------------------- the exact motor lag
@pytest.mark.parametrize('w0, c, tau_m, a_max', [
    (650.0, 900.0, 0.05, math.inf),      # lag only, spin up
    (900.0, 300.0, 0.02, math.inf),      # lag only, spin down
    (650.0, 900.0, 0.05, 2000.0),        # rate-limited for the whole step
    (800.0, 1000.0, 0.02, 8000.0),       # the ramp ends inside the step, then the lag
    (650.0, 652.0, 0.05, 2000.0),        # small error: the lag never reaches the limit
    (900.0, 700.0, 0.0, 30000.0),        # no lag, rate limit: ramp, then hold at c
    (900.0, 300.0, 0.0, 5000.0),         # no lag, ramp for the whole step
])
def test_lag_step_is_the_exact_solution(w0, c, tau_m, a_max):
    """Against solve_ivp with rtol 1e-12 (the reference's own error is ~1e-12 of |ω| and of
    ∫ω² ~ 1e4 rad²/s): 1e-8 relative leaves four orders of margin; a discretisation error of
    the lag (e.g. Euler: ~h/τ_m relative) would be 1e-1."""
    got_w, got_i = lag_step(w0, c, H, tau_m, a_max)
    ref_w, ref_i = _lag_reference(w0, c, H, tau_m, a_max)
    assert got_w == pytest.approx(ref_w, rel=1e-8)
    assert got_i == pytest.approx(ref_i, rel=1e-8)


@pytest.mark.parametrize('tau_m, a_max', [(0.03, math.inf), (0.03, 3000.0), (0.0, 3000.0)])
def test_two_half_steps_are_one_step(tau_m, a_max):
    """An exact discretisation composes: ω after two steps h/2 equals ω after one step h,
    and the two integrals of ω² add up to the one (to round-off, ~1e-13 relative)."""
    rng = np.random.default_rng(1)
    for _ in range(50):
        w0, c = rng.uniform(100.0, 1000.0, 2)
        w_half, i1 = lag_step(w0, c, H / 2, tau_m, a_max)
        w_full2, i2 = lag_step(w_half, c, H / 2, tau_m, a_max)
        w_full, i = lag_step(w0, c, H, tau_m, a_max)
        assert w_full2 == pytest.approx(w_full, rel=1e-13)
        assert i1 + i2 == pytest.approx(i, rel=1e-12)


def test_rotor_state_stays_in_band_and_within_the_rate_limit():
    a_max = 4000.0
    rm = RotorModel(ROTOR, H, 0.03, a_max)
    rng = np.random.default_rng(2)
    w = (650.0,) * 4
    for _ in range(300):
        cmd = rng.uniform(-2e5, 2e6, 4)  # far outside [ω_min², ω_max²] and negative
        nxt, msq = rm.step(w, *cmd)
        assert all(ROTOR.omega_min <= x <= ROTOR.omega_max for x in nxt)
        assert all(abs(x - y) <= a_max * H * (1 + 1e-12) for x, y in zip(nxt, w))
        assert all(ROTOR.omega_min ** 2 * (1 - 1e-12) <= m <= ROTOR.omega_max ** 2 * (1 + 1e-12)
                   for m in msq)
        w = nxt


def test_pure_lag_fast_path_equals_the_general_solution():
    """The precomputed-E path of RotorModel.step is lag_step with the step h (round-off)."""
    rm = RotorModel(ROTOR, H, 0.04)
    rng = np.random.default_rng(3)
    w = tuple(rng.uniform(100.0, 1000.0, 4))
    cmd = rng.uniform(100.0 ** 2, 1000.0 ** 2, 4)
    nxt, msq = rm.step(w, *cmd)
    for i in range(4):
        ref_w, ref_i = lag_step(w[i], math.sqrt(cmd[i]), H, 0.04)
        assert nxt[i] == pytest.approx(ref_w, rel=1e-14)
        assert msq[i] == pytest.approx(ref_i / H, rel=1e-13)


def test_step_response_follows_the_first_order_lag():
    """From hover, a step command: ω_k = c + (ω_0 − c) e^{−k h/τ_m} at every step (the exact
    discretisation, so to round-off after 100 steps), i.e. 63 % of the way after τ_m."""
    tau_m = 0.05
    plant = Plant(MASS, J, H, g=G, rotor=ROTOR, motor_time_constant=tau_m)
    w0 = plant.rotor_speed[0]
    assert w0 == pytest.approx(math.sqrt(MASS * G / (4 * ROTOR.k_f)), rel=1e-15)
    c = 800.0
    for k in range(1, 101):
        plant.step(None, None, np.full(4, c * c))
        want = c + (w0 - c) * math.exp(-k * H / tau_m)
        assert plant.rotor_speed == pytest.approx((want,) * 4, rel=1e-13)
    # the thrust applied over a step is the exact average of k_f Σω² over it
    w = plant.rotor_speed[0]
    f_a, _ = plant.actuate(None, None, np.full(4, c * c))
    _, integral = lag_step(w, c, H, tau_m)
    assert f_a == pytest.approx(4 * ROTOR.k_f * integral / H, rel=1e-13)


def test_rotor_wrench_is_eq44_and_instantaneous_rotors_reproduce_the_mixer():
    """K comes from the mixer law; with τ_m = 0 the plant's wrench is the mixer's produced
    wrench K ω̄² bit for bit (both sum rotor by rotor), for saturated commands too."""
    rm = RotorModel(ROTOR, H)
    assert np.array_equal(rm.K, mixer_matrix(ROTOR.k_f, ROTOR.k_tau, ROTOR.D))
    from quad_geometric_control.core.laws.mixer import FastMixer
    mixer = FastMixer(ROTOR)
    rng = np.random.default_rng(4)
    for _ in range(200):
        mix = mixer.mix(rng.uniform(0.0, 120.0), rng.normal(size=3) * [5.0, 5.0, 0.5])
        nxt, msq = rm.step(None, *mix.omega_sq)
        f, t0, t1, t2 = rm.wrench(*msq)
        assert f == mix.f and (t0, t1, t2) == tuple(mix.tau)
        assert nxt == tuple(mix.omega)
    # a positive roll torque comes from rotor 4 (left), as the mixer's docstring says
    base = ROTOR.omega_min ** 2
    _, tau1, _, _ = rm.wrench(base, base, base, base + 1e5)
    assert tau1 > 0.0


def test_model_error_top_speed_limits_the_simulated_rotors():
    raw = read_param_file(CONFIG / 'waypoint_flight.yaml')
    raw.setdefault('simulator', {})['model_error.rotor_speed_max'] = 700.0
    sc = scenario_from_flat(validated_groups(raw))
    plant = Plant.from_scenario(sc)
    f_a, _ = plant.actuate(None, None, np.full(4, 1000.0 ** 2))
    assert f_a == pytest.approx(4 * ROTOR.k_f * 700.0 ** 2, rel=1e-15)


# ----------------------------------------------------------------- Plant
def test_ideal_actuators_apply_the_wrench_exactly():
    """vehicle.actuators: ideal — the step is LGVI.step with the commanded (f, τ), whatever
    the mixer would have made of them (here an infeasible yaw torque)."""
    rng = np.random.default_rng(5)
    R0 = exp_so3(rng.normal(size=3))
    s0 = RigidBodyState(R=R0, b=rng.normal(size=3), v=rng.normal(size=3),
                        Omega=rng.normal(size=3))
    plant = Plant(MASS, J, H, g=G, actuators='ideal', state=s0)
    assert plant.rotor_speed is None and plant.rotors is None
    lg = LGVI(MASS, J, H, g=G)
    s = s0
    for k in range(20):
        f, tau = rng.uniform(20.0, 60.0), rng.normal(size=3) * [1.0, 1.0, 3.0]
        assert plant.step(f, tau, omega_sq=np.full(4, -1.0)) == (f, tau)
        s = lg.step(s, f, tau, t_next=(k + 1) * H)
        assert np.array_equal(plant.state.R, s.R) and np.array_equal(plant.state.b, s.b)
        assert np.array_equal(plant.state.Omega, s.Omega)
        assert plant.state.t == (k + 1) * H and plant.k == k + 1


def test_plant_rejects_bad_commands_by_name():
    plant = Plant(MASS, J, H, g=G)
    with pytest.raises(ValueError, match='omega_sq must be finite'):
        plant.actuate(None, None, [1e5, np.nan, 1e5, 1e5])
    with pytest.raises(ValueError, match='omega_sq must be 4'):
        plant.actuate(None, None, [1e5, 1e5])
    with pytest.raises(RuntimeError, match='actuate'):
        plant.integrate()
    with pytest.raises(ValueError, match='ideal actuators need'):
        Plant(MASS, J, H, actuators='ideal').actuate(None, None, np.ones(4))
    with pytest.raises(ValueError, match='vehicle.actuators'):
        Plant(MASS, J, H, actuators='motors')
    with pytest.raises(ValueError, match='vehicle.motor_time_constant'):
        Plant(MASS, J, H, motor_time_constant=-0.01)


# ----------------------------------------------------------------- the batched twin
def _scenario(**params):
    """waypoint_flight.yaml with ``params`` (dotted names) set in their groups."""
    from quad_geometric_control.core.params import _INDEX
    raw = read_param_file(CONFIG / 'waypoint_flight.yaml')
    for key, value in params.items():
        raw.setdefault(_INDEX[key][0], {})[key] = value
    return scenario_from_flat(validated_groups(raw))


DISTURBED = {'disturbance.wind_force_ned': [2.0, -1.0, 0.5],
             'disturbance.gust_std_ned': [1.0, 1.0, 0.5],
             'disturbance.torque_frd': [0.01, -0.01, 0.002],
             'disturbance.torque_gust_std_frd': [0.005, 0.005, 0.001], 'disturbance.seed': 3.0,
             'model_error.mass_scale': 1.1, 'model_error.inertia_scale': [0.9, 1.1, 1.0],
             'model_error.rotor_speed_max': 950.0}


@pytest.mark.parametrize('params', [
    {'vehicle.actuators': 'ideal'},
    {},                                                           # instantaneous rotors
    {'vehicle.motor_time_constant': 0.03},
    {'vehicle.motor_time_constant': 0.03, 'vehicle.rotor_accel_max': 5000.0},
    {'vehicle.motor_time_constant': 0.02, **DISTURBED},
    {'vehicle.linear_drag': 4.34},
    {'vehicle.linear_drag': 4.34, 'vehicle.motor_time_constant': 0.02, **DISTURBED},
], ids=['ideal', 'instant', 'lag', 'lag+rate', 'lag+disturbed', 'drag', 'drag+disturbed'])
def test_batch_plant_equals_plant_vehicle_by_vehicle(params):
    """40 steps of random commands on 16 vehicles: each equals a scalar Plant fed the same
    commands, to round-off (1e-12: the kernels' summation orders differ, ~1e-15 per step on
    states of size ≤ 10, grown by the 40 steps of a mildly unstable open loop)."""
    sc = _scenario(**params)
    n, steps = 16, 40
    rng = np.random.default_rng(6)
    R0 = np.array([exp_so3(rng.normal(size=3)) for _ in range(n)])
    b0, v0, W0 = (rng.normal(size=(n, 3)) for _ in range(3))
    singles = [Plant.from_scenario(sc, RigidBodyState(R=R0[i], b=b0[i], v=v0[i],
                                                      Omega=W0[i])) for i in range(n)]
    bp = BatchPlant.from_scenario(sc, n, ws=Scratch(n))
    R, b, v, W = (np.ascontiguousarray(x) for x in (np.transpose(R0, (1, 2, 0)), b0.T, v0.T,
                                                    W0.T))
    mixer = Mixer(sc.vehicle.rotor)
    for k in range(steps):
        f = rng.uniform(20.0, 70.0, n)
        tau = rng.normal(size=(3, n)) * np.array([[0.5], [0.5], [0.05]])
        wsq = np.array([mixer.mix(f[i], tau[:, i]).omega_sq for i in range(n)]).T
        fa, taua = bp.actuate(f, tau, wsq)
        R, b, v, W, failed = bp.integrate(R, b, v, W)
        assert not failed.any()
        for i, p in enumerate(singles):
            fa_i, taua_i = p.step(f[i], tau[:, i], wsq[:, i])
            assert abs(fa[i] - fa_i) <= 1e-12 * abs(fa_i)
            assert np.max(np.abs(taua[:, i] - taua_i)) <= 1e-12
    for i, p in enumerate(singles):
        assert np.max(np.abs(R[:, :, i] - p.state.R)) < 1e-12
        assert np.max(np.abs(b[:, i] - p.state.b)) < 1e-12
        assert np.max(np.abs(W[:, i] - p.state.Omega)) < 1e-12
        if p.rotor_speed is not None:
            assert np.max(np.abs(bp.rotor_speed[:, i] - p.rotor_speed)) < 1e-9


CIRCLE = {'vehicle.actuators': 'ideal', 'trajectory.type': 'circle', 'trajectory.radius': 1.0,
          'trajectory.omega': 1.5, 'trajectory.center_ned': [0.0, 0.0, -1.0],
          'initial.position_ned': [1.0, 0.0, -1.0], 'initial.velocity_ned': [0.0, 1.5, 0.0],
          'duration': 10.0}


def _circle_error(**params):
    """max and min ‖b − b_d‖ over the last 2 s of 10 s on a 1 m circle at 1.5 rad/s."""
    from quad_geometric_control.core.closed_loop import run_closed_loop
    log, _ = run_closed_loop(_scenario(**CIRCLE, **params))
    e = np.linalg.norm(log['pos_err'][log['t'] > 8.0], axis=1)
    return float(e.max()), float(e.min())


def test_linear_drag_lags_a_path_as_eq17_predicts_and_the_feedforward_removes_it():
    """A drag −D v on the vehicle (D = 4.34 N·s/m: PX4 SIH's 1 s⁻¹ on the paper's mass),
    a 1 m circle flown at ω = 1.5 rad/s (1.5 m/s), waypoint_flight's P = 38, L_v = 25.

    Without the feed-forward, eq. (17) leaves m b̃̈ + (L_v + D) b̃̇ + P b̃ = −D v_d: on the
    circle a steady error of size D ω r / |P − m ω² + i ω (L_v + D)| = 0.1245 m. With
    −D v_d in eq. (17) the forcing is gone. The attitude loop's own tracking error (the
    drag-free run's, ≈ 6 mm) bounds what else moves b̃; the transient has decayed by
    e^(−(L_v + D)/(2m)·8 s) ≈ e⁻²⁷. The paper's Ω_d (finite differences) keeps the
    unmodelled case linear: the analytic Ω_d differentiates the model's acceleration,
    and a drag the model lacks feeds a wrong rotation forward (0.20 m, Φ to 6°)."""
    m, P, L, D, w, r = 4.34, 38.0, 25.0, 4.34, 1.5, 1.0
    predicted = D * w * r / abs(P - m * w * w + 1j * w * (L + D))
    assert predicted == pytest.approx(0.1245, abs=1e-4)
    fd = {'omega_d.method': 'finite_difference'}
    floor_fd, _ = _circle_error(**fd)
    hi, lo = _circle_error(**fd, **{'vehicle.linear_drag': D, 'drag_feedforward': False})
    assert predicted - floor_fd <= lo <= hi <= predicted + floor_fd
    floor, _ = _circle_error()                                   # analytic Ω_d, no drag
    assert floor < 0.01
    with_ff, _ = _circle_error(**{'vehicle.linear_drag': D})    # drag_feedforward: true
    assert with_ff <= floor
    with_ff_fd, _ = _circle_error(**fd, **{'vehicle.linear_drag': D})
    assert with_ff_fd <= floor_fd


def test_linear_drag_is_validated():
    with pytest.raises(ValueError, match='vehicle.linear_drag'):
        Plant(MASS, J, H, linear_drag=-1.0)
    with pytest.raises(ParameterError, match='vehicle.linear_drag'):
        _scenario(**{'vehicle.linear_drag': -0.5})


def test_batch_plant_refuses_odometry_noise():
    sc = _scenario(**{'odom_noise.position_std': 0.01})
    with pytest.raises(ValueError, match='odom_noise'):
        BatchPlant.from_scenario(sc, 4)
    assert dist.config_from_flat(sc.flat['simulator']).has_odometry_error


def test_a_velocity_bias_in_the_odometry_moves_the_hover_by_the_eq17_offset():
    """An estimator whose velocity is δv off (PX4's EKF2 on SIH: 0.07–0.16 m/s) and whose
    position is right. With the paper's Ω_d (finite differences of R_d, eq. 45) a steady R_d
    gives Ω_d = 0, and at rest eq. (17) balances P b̃ + L_v δv = 0: the vehicle hovers
    b̃ = −P⁻¹ L_v δv off its reference (waypoint_flight: P = 38, L_v = 25 per axis, so
    −0.658 δv). The position loop's slowest pole is at −L_v/(2m) ≈ −2.9 1/s: after 20 s the
    transient is e⁻⁵⁷ of the initial one, and the offset must hold to round-off.

    The analytic Ω_d differentiates φ̄_c along the measured velocity, φ̄̇_c = P ṽ + …, so
    the biased velocity makes it feed forward a rotation of R_d that does not happen
    (|P δv|/(m g) ≈ 0.13 rad/s here): the attitude law holds a small tilt against it and the
    horizontal offset grows. The vertical one is unchanged (no rotation is involved)."""
    from quad_geometric_control.core.closed_loop import run_closed_loop
    dv = np.array([0.15, -0.1, 0.05])
    expected = -(25.0 / 38.0) * dv
    paper = _scenario(**{'odom_noise.velocity_bias_ned': list(dv), 'duration': 20.0,
                         'omega_d.method': 'finite_difference'})
    log, _ = run_closed_loop(paper)
    np.testing.assert_allclose(log['pos_err'][-1], expected, atol=1e-9)
    analytic = _scenario(**{'odom_noise.velocity_bias_ned': list(dv), 'duration': 20.0})
    assert dist.config_from_flat(analytic.flat['simulator']).has_odometry_error
    log_a, _ = run_closed_loop(analytic)
    e = log_a['pos_err'][-1]
    assert e[2] == pytest.approx(expected[2], abs=1e-9)
    ratio = np.linalg.norm(e[:2]) / np.linalg.norm(expected[:2])
    assert 1.0 < ratio < 1.5
    assert np.dot(e[:2], expected[:2]) / (np.linalg.norm(e[:2]) * np.linalg.norm(expected[:2])) \
        > math.cos(math.radians(10.0))
    log0, _ = run_closed_loop(_scenario(duration=20.0))
    assert np.abs(log0['pos_err'][-1]).max() < 1e-9              # no bias: on the point


def test_a_position_bias_in_the_odometry_moves_the_hover_by_minus_the_bias():
    """A position estimate δb off: the law brings the *estimate* to the reference, so the
    vehicle sits −δb off (after 20 s, to round-off as above)."""
    from quad_geometric_control.core.closed_loop import run_closed_loop
    db = np.array([-0.2, 0.1, 0.3])
    sc = _scenario(**{'odom_noise.position_bias_ned': list(db), 'duration': 20.0})
    log, _ = run_closed_loop(sc)
    np.testing.assert_allclose(log['pos_err'][-1], -db, atol=1e-9)


def test_odometry_bias_is_validated():
    with pytest.raises(ValueError, match='velocity_bias_ned'):
        dist.DisturbanceConfig(velocity_bias_ned=(0.0, float('nan'), 0.0))
    with pytest.raises(ValueError, match='position_bias_ned'):
        dist.DisturbanceConfig(position_bias_ned=(0.0, 0.0))
