"""Setpoint builders, the thrust model, telemetry → core state, and PX4 mode packing."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as common2
from scipy.spatial.transform import Rotation

from quad_geometric_control.core.so3 import matrix_from_quat_wxyz
from quad_geometric_control.mavlink import px4
from quad_geometric_control.mavlink.setpoints import (
    TelemetryError, ThrustModel, attitude_thrust_setpoint, body_rates_thrust_setpoint,
    state_from_local_position_attitude, state_from_odometry)

M, G = 4.34, 9.81
NAN21 = [float('nan')] * 21


def roundtrip(msg):
    """Pack and re-parse (float32 on the wire)."""
    return common2.MAVLink(None).parse_buffer(msg.pack(common2.MAVLink(None, 1, 1)))[0]


# ----------------------------------------------------------------------- thrust model
def test_hover_model_is_linear_model_with_f_max_from_hover():
    hov = ThrustModel.from_hover_thrust(0.4, M, G)
    lin = ThrustModel.linear(M * G / 0.4)
    for f in np.linspace(0.0, lin.f_max, 11):
        assert hov.normalise(f).value == pytest.approx(lin.normalise(f).value, rel=1e-12)
    assert hov.normalise(M * G) == (pytest.approx(0.4), False)
    assert hov.force(0.4) == pytest.approx(M * G)


def test_thrust_clamped_and_saturation_reported():
    tm = ThrustModel.linear(50.0)
    assert tm.normalise(25.0) == (0.5, False)
    assert tm.normalise(60.0) == (1.0, True)
    assert tm.normalise(-1.0) == (0.0, True)
    assert tm.normalise(50.0) == (1.0, False)
    assert tm.force(2.0) == 50.0 and tm.force(-0.1) == 0.0 and tm.force(float('nan')) == 0.0
    with pytest.raises(ValueError, match='finite'):
        tm.normalise(float('nan'))


@pytest.mark.parametrize('kwargs,match', [(dict(f_max=0.0), 'f_max'), (dict(f_max=-1.0), 'f_max'),
                                          (dict(f_max=10.0, kind='cubic'), 'kind')])
def test_thrust_model_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ThrustModel(**kwargs)
    with pytest.raises(ValueError, match='hover_thrust'):
        ThrustModel.from_hover_thrust(1.0, M)


# ----------------------------------------------------------------------- setpoints
@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
    lambda q: sum(x * x for x in q) > 1e-3))
def test_attitude_quaternion_roundtrip_gives_R_d(q):
    R_d = matrix_from_quat_wxyz(q)
    sp = attitude_thrust_setpoint(R_d, 20.0, ThrustModel.linear(40.0), target_system=1,
                                  target_component=1, time_boot_ms=0)
    m = roundtrip(sp.message)
    assert m.q[0] >= 0.0
    ref = Rotation.from_quat([m.q[1], m.q[2], m.q[3], m.q[0]]).as_matrix()   # scipy: x,y,z,w
    np.testing.assert_allclose(ref, R_d, atol=2e-6)


def test_setpoint_builders_reject_bad_input():
    tm = ThrustModel.linear(40.0)
    kw = dict(target_system=1, target_component=1, time_boot_ms=0)
    with pytest.raises(ValueError, match='R_d'):
        attitude_thrust_setpoint(2.0 * np.eye(3), 10.0, tm, **kw)
    with pytest.raises(ValueError, match='R_d'):
        attitude_thrust_setpoint(np.diag([1.0, 1.0, -1.0]), 10.0, tm, **kw)   # reflection
    with pytest.raises(ValueError, match='finite'):
        attitude_thrust_setpoint(np.eye(3), float('inf'), tm, **kw)
    with pytest.raises(ValueError, match='Omega_d_frd'):
        body_rates_thrust_setpoint([0.0, float('nan'), 0.0], 10.0, tm, **kw)
    with pytest.raises(ValueError, match='target_system'):
        body_rates_thrust_setpoint([0, 0, 0], 10.0, tm, target_system=256, target_component=1,
                                   time_boot_ms=0)


# ----------------------------------------------------------------------- telemetry
def _pose():
    """Vehicle heading east (yaw 90°), pitched nose-up 10°, flying north at 2 m/s, climbing."""
    R = Rotation.from_euler('ZYX', [90.0, 10.0, 0.0], degrees=True).as_matrix()
    b = np.array([3.0, -1.0, -5.0])
    v = np.array([2.0, 0.0, -0.5])
    Omega = np.array([0.05, -0.1, 0.2])
    return R, b, v, Omega


def _odometry(R, b, vel, Omega, child, q=None, frame=common2.MAV_FRAME_LOCAL_NED, quality=100):
    qq = Rotation.from_matrix(R).as_quat()
    q = [qq[3], qq[0], qq[1], qq[2]] if q is None else q
    return common2.MAVLink_odometry_message(
        12_345_678, frame, child, *b, q, *vel, *Omega, NAN21, NAN21,
        estimator_type=common2.MAV_ESTIMATOR_TYPE_AUTOPILOT, quality=quality)


def test_known_ned_frd_odometry_decodes_to_the_right_state():
    R, b, v, Omega = _pose()
    # body x points east and up 10°: the attitude really is what the text says
    np.testing.assert_allclose(R[:, 0], [0.0, math.cos(math.radians(10)), -math.sin(math.radians(10))],
                               atol=1e-12)
    ned = state_from_odometry(roundtrip(_odometry(R, b, v, Omega, common2.MAV_FRAME_LOCAL_NED)))
    frd = state_from_odometry(roundtrip(_odometry(R, b, R.T @ v, Omega, common2.MAV_FRAME_BODY_FRD)))
    for s in (ned, frd):
        np.testing.assert_allclose(s.R, R, atol=2e-6)
        np.testing.assert_allclose(s.b, b, atol=1e-6)
        np.testing.assert_allclose(s.v, v, atol=2e-6)
        np.testing.assert_allclose(s.Omega, Omega, atol=1e-7)
        assert s.t == pytest.approx(12.345678)
    # the body-frame velocity really is different from the NED one
    assert np.linalg.norm(R.T @ v - v) > 1.0


@pytest.mark.parametrize('change,match', [
    (dict(q=[float('nan'), 0, 0, 0]), 'ODOMETRY.q'),
    (dict(q=[0.0, 0.0, 0.0, 0.0]), 'non-zero quaternion'),
    (dict(q=[2.0, 0.0, 0.0, 0.0]), 'unit quaternion'),
    (dict(frame=common2.MAV_FRAME_BODY_FRD), 'frame_id'),
    (dict(frame=4), 'frame_id'),                       # MAV_FRAME_LOCAL_ENU
    (dict(child=common2.MAV_FRAME_BODY_NED), 'child_frame_id'),
    (dict(quality=-1), 'quality'),
])
def test_malformed_odometry_rejected(change, match):
    R, b, v, Omega = _pose()
    kw = dict(child=common2.MAV_FRAME_LOCAL_NED)
    kw.update(change)
    child = kw.pop('child')
    with pytest.raises(TelemetryError, match=match):
        state_from_odometry(roundtrip(_odometry(R, b, v, Omega, child, **kw)))


def test_nan_velocity_rejected():
    R, b, v, Omega = _pose()
    with pytest.raises(TelemetryError, match='velocity'):
        state_from_odometry(_odometry(R, b, [np.nan, 0, 0], Omega, common2.MAV_FRAME_LOCAL_NED))


def test_local_position_plus_attitude_quaternion():
    R, b, v, Omega = _pose()
    qq = Rotation.from_matrix(R).as_quat()
    attq = roundtrip(common2.MAVLink_attitude_quaternion_message(
        5000, qq[3], qq[0], qq[1], qq[2], *Omega, [0, 0, 0, 0]))
    lpos = roundtrip(common2.MAVLink_local_position_ned_message(4990, *b, *v))
    s = state_from_local_position_attitude(lpos, attq)
    np.testing.assert_allclose(s.R, R, atol=2e-6)
    np.testing.assert_allclose(s.b, b, atol=1e-6)
    np.testing.assert_allclose(s.v, v, atol=1e-6)
    np.testing.assert_allclose(s.Omega, Omega, atol=1e-7)
    assert s.t == 5.0
    stale = common2.MAVLink_local_position_ned_message(4000, *b, *v)
    with pytest.raises(TelemetryError, match='apart'):
        state_from_local_position_attitude(stale, attq)


# ----------------------------------------------------------------------- PX4 modes
def test_custom_mode_packing_matches_px4_union():
    # union px4_custom_mode { struct { uint16 reserved; uint8 main_mode; uint8 sub_mode; }; uint32 data; }
    import struct
    for main, sub in [(6, 0), (4, 3), (4, 6), (3, 0)]:
        data = struct.unpack('<I', struct.pack('<HBB', 0, main, sub))[0]
        assert px4.pack_custom_mode(main, sub) == data
        assert px4.unpack_custom_mode(data) == (main, sub)
    assert px4.OFFBOARD.custom_mode == 0x00060000
    assert px4.HOLD.name == 'AUTO.LOITER' and px4.OFFBOARD.name == 'OFFBOARD'
    with pytest.raises(ValueError):
        px4.pack_custom_mode(256)


def test_decode_heartbeat():
    hb = common2.MAVLink_heartbeat_message(2, 12, 1 | 128, px4.OFFBOARD.custom_mode, 4, 3)
    d = px4.decode_heartbeat(roundtrip(hb))
    assert d.armed and d.in_offboard and d.mode == px4.OFFBOARD
    d2 = px4.decode_heartbeat(roundtrip(common2.MAVLink_heartbeat_message(
        2, 12, 1, px4.HOLD.custom_mode, 3, 3)))
    assert not d2.armed and not d2.in_offboard and d2.mode == px4.HOLD


# ----------------------------------------------------------------------- PX4's own position control
def test_position_target_carries_position_velocity_acceleration_and_yaw():
    from quad_geometric_control.mavlink.setpoints import position_target_setpoint
    b, v, a = (1.5, -0.25, -1.0), (0.5, 0.125, -0.0625), (0.75, -1.5, 0.25)
    sp = position_target_setpoint(b, v, a, 0.5, target_system=1, target_component=1,
                                  time_boot_ms=1234)
    msg = roundtrip(sp.message)          # values chosen exact in float32
    assert msg.get_type() == 'SET_POSITION_TARGET_LOCAL_NED'
    assert msg.coordinate_frame == common2.MAV_FRAME_LOCAL_NED
    assert (msg.x, msg.y, msg.z) == b and (msg.vx, msg.vy, msg.vz) == v
    assert (msg.afx, msg.afy, msg.afz) == a and msg.yaw == 0.5
    mask = msg.type_mask
    # PX4 (mavlink_receiver.cpp) uses a field unless its IGNORE bit is set; FORCE would be
    # refused: position, velocity, acceleration and yaw on, yaw rate off
    for bit in ('X', 'Y', 'Z', 'VX', 'VY', 'VZ', 'AX', 'AY', 'AZ', 'YAW'):
        assert not mask & getattr(common2, f'POSITION_TARGET_TYPEMASK_{bit}_IGNORE'), bit
    assert mask & common2.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
    assert not mask & common2.POSITION_TARGET_TYPEMASK_FORCE_SET
    assert math.isnan(sp.thrust) and not sp.thrust_saturated


@pytest.mark.parametrize('kw,match', [(dict(b=(0, float('nan'), 0)), 'b must'),
                                      (dict(v=(0, 0)), 'v must'),
                                      (dict(a=(0, 0, float('inf'))), 'a must'),
                                      (dict(yaw=float('nan')), 'yaw')])
def test_position_target_rejects_bad_input(kw, match):
    from quad_geometric_control.mavlink.setpoints import position_target_setpoint
    args = dict(b=(0, 0, -1), v=(0, 0, 0), a=(0, 0, 0), yaw=0.0)
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        position_target_setpoint(args['b'], args['v'], args['a'], args['yaw'],
                                 target_system=1, target_component=1, time_boot_ms=0)


def test_attitude_lead_carries_the_target_ahead_along_its_own_rotation():
    """``attitude_lead_s`` τ: for a target turning at a constant Ω_d (Ω̇_d = 0) the led
    R_d is exactly R_d(t + τ) = R_d exp(τ Ω_d^); with Ω̇_d ≠ 0 the second-order term is
    ½ τ² Ω̇_d (for Ω_d ∥ Ω̇_d exact too: one axis). τ = 0 sends the target as computed; the
    thrust f = e3ᵀRᵀφ̄_c (eq. 18) does not change; body rates are not led."""
    from quad_geometric_control.core.laws.attitude import AttitudeGains
    from quad_geometric_control.core.so3 import exp_so3
    from quad_geometric_control.core.types import AttitudeTarget
    from quad_geometric_control.mavlink.bridge import setpoint_of_target
    R_d0 = exp_so3(np.array([0.3, -0.2, 0.5]))
    axis = np.array([0.2, 0.5, -0.4]) / np.linalg.norm([0.2, 0.5, -0.4])
    W, dW = 1.7 * axis, 0.9 * axis
    tgt = AttitudeTarget(R_d=R_d0, Omega_d=W, dOmega_d=dW, phi_c=np.array([1.0, -2.0, 40.0]),
                         f=0.0, t=0.0)
    R = exp_so3(np.array([0.1, 0.0, 0.2]))
    gains = AttitudeGains(K=(1.2, 1.1, 1.0), kappa=2.0, p=1.1)
    kind, R0, f0 = setpoint_of_target(tgt, R, 'attitude', gains)
    assert kind == 'attitude' and np.array_equal(R0, R_d0)
    tau = 0.15
    _, Rl, fl = setpoint_of_target(tgt, R, 'attitude', gains, tau)
    angle = 1.7 * tau + 0.5 * 0.9 * tau * tau            # θ(τ) = |Ω| τ + ½ |Ω̇| τ²
    np.testing.assert_allclose(Rl, R_d0 @ exp_so3(angle * axis), atol=1e-14)
    assert fl == f0
    const = AttitudeTarget(R_d=R_d0, Omega_d=W, dOmega_d=np.zeros(3), phi_c=tgt.phi_c, f=0.0,
                           t=0.0)
    _, Rc, _ = setpoint_of_target(const, R, 'attitude', gains, tau)
    np.testing.assert_allclose(Rc, R_d0 @ exp_so3(tau * W), atol=1e-14)
    _, rates, _ = setpoint_of_target(tgt, R, 'body_rates', gains, tau)
    np.testing.assert_array_equal(rates, setpoint_of_target(tgt, R, 'body_rates', gains)[1])


def _fly_circle_through_the_inner_loop(lead_s: float, T: float = 12.0):
    """RMS and max ‖b − b_d‖ over the last 4 s of a 1 m circle at 1.5 rad/s: eq. (17)–(21)
    at 50 Hz (the bridge's setpoint rate) → ``setpoint_of_target`` (attitude mode, lead
    ``lead_s``) → the test vehicle's PX4-like attitude/rate cascade at 250 Hz → the core
    plant (ideal actuators). No network: the loop the MAVLink flight closes, stepped."""
    from quad_geometric_control.core.laws.attitude import AttitudeGains
    from quad_geometric_control.core.laws.position import FastPositionController, PositionGains
    from quad_geometric_control.core.plant.vehicle import Plant
    from quad_geometric_control.core.trajectory import CircleTrajectory
    from quad_geometric_control.core.types import RigidBodyState
    from quad_geometric_control.mavlink.bridge import setpoint_of_target
    from quad_geometric_control.sim.vehicle_endpoint import AttitudeRateController
    m, g, J, h = 4.34, 9.81, np.diag([0.0820, 0.0845, 0.1377]), 1.0 / 250.0
    plan = CircleTrajectory(center=np.array([0.0, 0.0, -1.0]), radius=1.0, omega=1.5,
                            yaw_mode='constant', yaw=0.0)
    s0 = plan.sample(0.0)
    plant = Plant(m, J, h, actuators='ideal', state=RigidBodyState(
        R=np.eye(3), b=s0.b.copy(), v=s0.v.copy(), Omega=np.zeros(3)))
    law = FastPositionController(m, g, PositionGains(P=np.diag([38.0] * 3),
                                                     L_v=np.diag([25.0] * 3),
                                                     s_d_method='heading'), 5 * h)
    inner = AttitudeRateController(J, h)
    gains = AttitudeGains(K=(1.2, 1.1, 1.0), kappa=2.0, p=1.1)
    err = []
    for k in range(int(round(T / h))):
        s = plant.state
        if k % 5 == 0:
            ref = plan.sample(s.t)
            _, R_sp, f = setpoint_of_target(law.update(s, ref), s.R, 'attitude', gains,
                                            lead_s)
            if s.t > T - 4.0:
                err.append(float(np.linalg.norm(s.b - ref.b)))
        plant.step(f, inner.torque(s.Omega, inner.rate_setpoint(s.R, R_sp)))
    return math.sqrt(float(np.mean(np.square(err)))), max(err)


def test_attitude_lead_compensates_a_px4_like_attitude_loop():
    """The test vehicle's attitude loop (PX4's MC_ROLL_P = 6.5 rad/s per rad) is first
    order with τ = 1/6.5 = 0.154 s: it flies R_d late by ~τ, and on a circle at 1.5 m/s
    that lag alone costs 5 cm (eq. 17's feedback sees a tilt that comes late). Sending R_d
    τ ahead (``attitude_lead_s``) removes most of it: 0.5 cm here, and the error is
    smallest near τ (0.1 s and 0.2 s leave 1.9 and 1.5 cm). The same lag measured on
    PX4 SIH is ~0.15 s (docs/mavlink.md)."""
    tau = 1.0 / 6.5
    rms0, _ = _fly_circle_through_the_inner_loop(0.0)
    rms_tau, max_tau = _fly_circle_through_the_inner_loop(tau)
    rms_short, _ = _fly_circle_through_the_inner_loop(0.1)
    rms_long, _ = _fly_circle_through_the_inner_loop(0.2)
    assert 0.03 < rms0 < 0.08                      # the lag is real and of this size
    assert rms_tau < 0.15 * rms0 and max_tau < 0.01
    assert rms_tau < rms_short < rms0 and rms_tau < rms_long < rms0
