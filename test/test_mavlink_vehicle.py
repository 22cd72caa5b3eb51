"""The PX4-like test vehicle: commands, OFFBOARD rules, failsafe, inner loop, ground contact.

Driven over an in-memory pipe by a raw pymavlink packer, so every check is deterministic.
"""
import math
import subprocess
import sys

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as common2
from scipy.spatial.transform import Rotation

from quad_geometric_control.mavlink import messages as M
from quad_geometric_control.mavlink import px4
from quad_geometric_control.mavlink.setpoints import ThrustModel, attitude_thrust_setpoint, \
    body_rates_thrust_setpoint
from quad_geometric_control.sim.testing import memory_pipe
from quad_geometric_control.sim.vehicle_endpoint import VehicleConfig, VehicleEndpoint

MASS, G = 4.34, 9.81


class Companion:
    def __init__(self, end, sysid=1, compid=191):
        self.end = end
        self.mav = common2.MAVLink(end, srcSystem=sysid, srcComponent=compid)
        self.parser = common2.MAVLink(None)
        self.seen = 0

    def send(self, msg):
        self.mav.send(msg)

    def received(self, mtype=None):
        out = []
        for raw in self.end.inbox:
            out += self.parser.parse_buffer(raw) or []
        self.end.inbox.clear()
        return [m for m in out if mtype is None or m.get_type() == mtype]

    def acks(self):
        return [(m.command, m.result) for m in self.received('COMMAND_ACK')]


def make(**cfg):
    near, far = memory_pipe()
    veh = VehicleEndpoint(VehicleConfig(**cfg), connection=near).open()
    return veh, Companion(far)


def test_statustext_goes_only_to_a_link_with_a_fresh_gcs_heartbeat():
    """PX4 (streams/STATUSTEXT.hpp) sends STATUSTEXT while the link's last MAV_TYPE_GCS
    HEARTBEAT is at most 2.5 s old; an onboard controller's heartbeat does not count."""
    veh, comp = make()
    comp.send(M.heartbeat_onboard())
    veh.step()
    assert not veh.gcs_connected
    comp.send(M.heartbeat_gcs())
    veh.step()
    t_hb = veh.t
    while veh.t - t_hb < 2.5 - 1.5 / veh.config.rate_hz:
        veh.step()
    assert veh.gcs_connected
    comp.received()
    comp.send(M.do_set_mode(1, 1, px4.MAIN_MODE_OFFBOARD))   # refused: no setpoints
    veh.step()
    assert [m for m in comp.received('STATUSTEXT')]
    veh.step()
    veh.step()
    assert not veh.gcs_connected
    comp.send(M.do_set_mode(1, 1, px4.MAIN_MODE_OFFBOARD))
    veh.step()
    assert not comp.received('STATUSTEXT') and veh.stats.statustext_dropped == 1


def sp_attitude(veh, R=np.eye(3), f=MASS * G, target=1):
    return attitude_thrust_setpoint(R, f, veh.thrust_model, target_system=target,
                                    target_component=1, time_boot_ms=0).message


def stream(veh, comp, seconds, make_msg, rate=50.0):
    steps = int(round(seconds * veh.config.rate_hz))
    every = int(round(veh.config.rate_hz / rate))
    for k in range(steps):
        if k % every == 0:
            comp.send(make_msg())
        veh.step()


def test_offboard_refused_without_setpoints_then_accepted():
    veh, comp = make()
    comp.send(M.do_set_mode(1, 1, px4.MAIN_MODE_OFFBOARD))
    veh.step()
    msgs = comp.received()
    assert [(m.command, m.result) for m in msgs if m.get_type() == 'COMMAND_ACK'] == \
        [(176, common2.MAV_RESULT_TEMPORARILY_REJECTED)]
    assert veh.mode == px4.HOLD
    # no GCS on the link: PX4 keeps its STATUSTEXT to itself
    assert not [m for m in msgs if m.get_type() == 'STATUSTEXT']
    assert veh.stats.statustext_dropped == 1 and not veh.gcs_connected
    comp.send(M.heartbeat_gcs())
    comp.send(M.do_set_mode(1, 1, px4.MAIN_MODE_OFFBOARD))
    veh.step()
    msgs = comp.received()
    assert veh.gcs_connected
    assert any('no offboard signal' in m.text for m in msgs if m.get_type() == 'STATUSTEXT')
    stream(veh, comp, 0.5, lambda: sp_attitude(veh))
    comp.received()
    comp.send(M.do_set_mode(1, 1, px4.MAIN_MODE_OFFBOARD))
    veh.step()
    assert comp.acks() == [(176, common2.MAV_RESULT_ACCEPTED)] and veh.mode == px4.OFFBOARD


def test_packed_heartbeat_word_in_param2_is_a_silent_noop():
    veh, comp = make()
    stream(veh, comp, 0.2, lambda: sp_attitude(veh))
    comp.received()
    comp.send(M.command_long(1, 1, 176, (1.0, float(px4.OFFBOARD.custom_mode), 0.0)))
    veh.step()
    assert comp.acks() == [(176, common2.MAV_RESULT_ACCEPTED)]    # as PX4: (uint8)393216 = 0
    assert veh.mode == px4.HOLD


def test_manual_modes_refused_without_rc_and_hold_land_accepted():
    veh, comp = make()
    comp.send(M.do_set_mode(1, 1, px4.MAIN_MODE_POSCTL))
    comp.send(M.do_set_mode(1, 1, px4.LAND.main, px4.LAND.sub))
    veh.step()
    assert comp.acks() == [(176, common2.MAV_RESULT_TEMPORARILY_REJECTED),
                           (176, common2.MAV_RESULT_ACCEPTED)]
    assert veh.mode == px4.LAND


def test_arming_rules():
    veh, comp = make(initial_mode=px4.OFFBOARD)
    comp.send(M.arm_disarm(1, 1, True))                   # OFFBOARD without signal
    veh.step()
    assert comp.acks() == [(400, common2.MAV_RESULT_TEMPORARILY_REJECTED)] and not veh.armed
    comp.send(M.arm_disarm(1, 1, True, force=True))
    veh.step()
    assert comp.acks() == [(400, common2.MAV_RESULT_ACCEPTED)] and veh.armed


def test_disarm_denied_in_flight_unless_forced():
    veh, comp = make()
    stream(veh, comp, 0.3, lambda: sp_attitude(veh, f=1.3 * MASS * G))
    comp.send(M.do_set_mode(1, 1, 6))
    comp.send(M.arm_disarm(1, 1, True))
    stream(veh, comp, 1.0, lambda: sp_attitude(veh, f=1.3 * MASS * G))
    assert not veh.landed and veh.state.b[2] < -0.3
    comp.received()
    comp.send(M.arm_disarm(1, 1, False))
    veh.step()
    assert comp.acks() == [(400, common2.MAV_RESULT_TEMPORARILY_REJECTED)] and veh.armed
    comp.send(M.arm_disarm(1, 1, False, force=True))
    veh.step()
    assert comp.acks() == [(400, common2.MAV_RESULT_ACCEPTED)] and not veh.armed


def test_commands_for_other_targets_are_acked_failed_and_not_executed():
    veh, comp = make()
    comp.send(M.arm_disarm(7, 1, True))
    comp.send(M.arm_disarm(1, 99, True))
    comp.send(M.command_long(1, 1, common2.MAV_CMD_NAV_TAKEOFF))
    veh.step()
    assert comp.acks() == [(400, common2.MAV_RESULT_FAILED), (400, common2.MAV_RESULT_FAILED),
                           (common2.MAV_CMD_NAV_TAKEOFF, common2.MAV_RESULT_UNSUPPORTED)]
    assert not veh.armed


def test_setpoints_for_other_systems_ignored_and_not_proof_of_life():
    veh, comp = make()
    stream(veh, comp, 0.5, lambda: sp_attitude(veh, target=7))
    assert veh.stats.setpoints_ignored == 25 and veh.stats.setpoints_accepted == 0
    assert not veh.offboard_available()


def test_accept_from_systems_filter():
    veh, comp = make(accept_from_systems=(1,))
    other = Companion(comp.end, sysid=42)
    other.send(M.arm_disarm(1, 1, True))
    veh.step()
    assert veh.stats.rx_foreign == 1 and not veh.armed and comp.acks() == []


def _fly_offboard(veh, comp, make_msg, seconds):
    stream(veh, comp, 0.3, make_msg)
    comp.send(M.do_set_mode(1, 1, 6))
    comp.send(M.arm_disarm(1, 1, True))
    stream(veh, comp, seconds, make_msg)


@pytest.mark.slow   # real-time flights
def test_offboard_loss_goes_to_hold_after_com_of_loss_t_and_holds_altitude():
    veh, comp = make()
    climb = lambda: sp_attitude(veh, f=1.15 * MASS * G)   # noqa: E731
    _fly_offboard(veh, comp, climb, 1.5)
    assert veh.mode == px4.OFFBOARD and not veh.landed
    t_last = veh.last_setpoint_time
    while veh.mode == px4.OFFBOARD and veh.t < t_last + 3.0:
        veh.step()
    assert veh.mode == px4.HOLD and veh.failsafe
    assert veh.t - t_last == pytest.approx(1.0, abs=2 * veh.h)
    z_hold = veh._hold_b[2]
    veh.run_for(6.0)
    assert veh.armed and abs(veh.state.b[2] - z_hold) < 0.3     # hold arrests the climb
    assert np.linalg.norm(veh.state.v) < 0.05
    hb = [m for m in comp.received('HEARTBEAT')][-1]
    assert px4.unpack_custom_mode(hb.custom_mode) == (4, 3)
    assert hb.system_status == common2.MAV_STATE_CRITICAL


@pytest.mark.slow   # real-time flights
def test_land_action_descends_and_disarms():
    veh, comp = make(offboard_loss_action='land')
    _fly_offboard(veh, comp, lambda: sp_attitude(veh, f=1.2 * MASS * G), 1.0)
    veh.run_for(1.1)
    assert veh.mode == px4.LAND
    veh.run_for(3.0)
    assert veh.state.v[2] == pytest.approx(0.7, abs=0.1) or veh.landed
    veh.run_for(12.0)
    assert veh.landed and not veh.armed and veh.state.b[2] == 0.0


def test_attitude_mode_tracks_the_commanded_attitude():
    veh, comp = make()
    R_d = Rotation.from_euler('ZYX', [30.0, 8.0, -5.0], degrees=True).as_matrix()
    f_tilt = MASS * G / R_d[2, 2]
    _fly_offboard(veh, comp, lambda: sp_attitude(veh, f=1.2 * MASS * G), 1.0)
    stream(veh, comp, 2.0, lambda: sp_attitude(veh, R=R_d, f=f_tilt))
    err = Rotation.from_matrix(R_d.T @ veh.state.R).magnitude()
    assert math.degrees(err) < 0.5


def test_rates_mode_tracks_the_commanded_rates():
    veh, comp = make()
    _fly_offboard(veh, comp, lambda: sp_attitude(veh, f=1.2 * MASS * G), 1.0)
    w_d = np.array([0.0, 0.0, 0.8])                       # pure yaw rate, level
    msg = lambda: body_rates_thrust_setpoint(w_d, MASS * G, veh.thrust_model,  # noqa: E731
                                             target_system=1, target_component=1,
                                             time_boot_ms=0).message
    yaw0 = math.atan2(veh.state.R[1, 0], veh.state.R[0, 0])
    stream(veh, comp, 1.0, msg)
    np.testing.assert_allclose(veh.state.Omega, w_d, atol=0.02)
    yaw1 = math.atan2(veh.state.R[1, 0], veh.state.R[0, 0])
    assert (yaw1 - yaw0) % (2 * math.pi) == pytest.approx(0.8 * 1.0, abs=0.15)


def _takeoff_time(veh, comp, f):
    _fly_offboard(veh, comp, lambda: sp_attitude(veh, f=f), 0.0)
    t_arm = veh.t
    while veh.landed and veh.t < t_arm + 2.0:
        stream(veh, comp, veh.h, lambda: sp_attitude(veh, f=f))
    return veh.t - t_arm


def test_rotors_with_motor_lag_delay_the_takeoff_as_the_lag_predicts():
    """actuators='rotors', τ_m = 50 ms (core/plant): from idle (ω_min) the rotors follow the
    climb command c (k_f c² = 1.2 m g/4) as c − (c − ω_min) e^{−t/τ_m}; the vehicle leaves
    the ground when 4 k_f ω² passes its weight, τ_m ln((c − ω_min)/(c − ω_hover)) ≈ 0.11 s
    later than with ideal actuators (to the step 1/250 s, twice for the two detections)."""
    tau_m, f = 0.05, 1.2 * MASS * G
    t_ideal = _takeoff_time(*make(), f)
    veh, comp = make(actuators='rotors', motor_time_constant=tau_m)
    t_rotors = _takeoff_time(veh, comp, f)
    k_f, w0 = veh.config.rotor.k_f, veh.config.rotor.omega_min
    c, w_hover = math.sqrt(f / (4 * k_f)), math.sqrt(MASS * G / (4 * k_f))
    delay = tau_m * math.log((c - w0) / (c - w_hover))
    assert t_rotors - t_ideal == pytest.approx(delay, abs=2 * veh.h)
    # and it flies: roll and pitch attitude set-points are tracked through the mixer and the
    # lag (yaw is not asked: c_tauf = 8e-4 m leaves the rotors ~0.04 N m of it)
    R_d = Rotation.from_euler('ZYX', [0.0, 8.0, -5.0], degrees=True).as_matrix()
    stream(veh, comp, 1.0, lambda: sp_attitude(veh, f=1.1 * MASS * G))
    stream(veh, comp, 3.0, lambda: sp_attitude(veh, R=R_d, f=MASS * G / R_d[2, 2]))
    assert math.degrees(Rotation.from_matrix(R_d.T @ veh.state.R).magnitude()) < 1.0
    assert all(w0 <= w <= veh.config.rotor.omega_max for w in veh.plant.rotor_speed)


def test_disarmed_vehicle_rests_on_the_ground():
    veh, comp = make()
    veh.run_for(3.0)
    assert veh.landed and veh.state.b[2] == 0.0 and np.all(veh.state.v == 0.0)


def test_thrust_below_weight_does_not_lift_off():
    veh, comp = make(disarm_preflight_s=None)
    _fly_offboard(veh, comp, lambda: sp_attitude(veh, f=0.9 * MASS * G), 2.0)
    assert veh.armed and veh.landed and veh.state.b[2] == 0.0


def test_preflight_auto_disarm():
    veh, comp = make(disarm_preflight_s=1.0)
    comp.send(M.arm_disarm(1, 1, True))
    veh.step()
    assert veh.armed
    veh.run_for(1.1)
    assert not veh.armed


def test_message_interval_changes_stream_rate():
    veh, comp = make()
    comp.send(M.set_message_interval(1, 1, common2.MAVLINK_MSG_ID_ODOMETRY, 100.0))
    comp.send(M.set_message_interval(1, 1, common2.MAVLINK_MSG_ID_ATTITUDE, 0.0))
    comp.send(M.set_message_interval(1, 1, common2.MAVLINK_MSG_ID_GPS_RAW_INT, 5.0))
    veh.step()
    assert comp.acks() == [(511, 0), (511, 0), (511, common2.MAV_RESULT_FAILED)]
    veh.run_for(2.0)
    counts = {}
    for m in comp.received():
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    assert counts['ODOMETRY'] == pytest.approx(200, abs=2)
    assert 'ATTITUDE' not in counts
    assert counts['ATTITUDE_QUATERNION'] == pytest.approx(100, abs=2)     # default 50 Hz
    assert counts['LOCAL_POSITION_NED'] == pytest.approx(60, abs=2)       # default 30 Hz
    assert counts['HEARTBEAT'] == pytest.approx(2, abs=1)


def test_timesync_reply_uses_vehicle_clock():
    veh, comp = make(boot_time_s=100.0)
    comp.send(M.timesync(0, 5))
    veh.step()
    replies = [m for m in comp.received('TIMESYNC') if m.ts1 == 5]
    assert len(replies) == 1 and replies[0].tc1 == pytest.approx(100.0e9, abs=1e7)


def test_random_bytes_do_not_break_the_vehicle():
    rng = np.random.default_rng(11)
    veh, comp = make()
    for _ in range(500):
        veh.inject_bytes(rng.integers(0, 256, size=int(rng.integers(1, 280)), dtype=np.uint8).tobytes())
        veh.inject_bytes(b'\xfd' + rng.integers(0, 256, size=40, dtype=np.uint8).tobytes())
    veh.step()
    assert veh.stats.rx_bad > 0
    comp.received()
    comp.send(M.arm_disarm(1, 1, True))
    veh.step()
    assert comp.acks() == [(400, 0)]


def test_config_validation():
    with pytest.raises(ValueError, match='offboard_loss_action'):
        VehicleConfig(offboard_loss_action='rtl')
    with pytest.raises(ValueError, match='stream'):
        VehicleConfig(stream_rates_hz={'GPS_RAW_INT': 1.0})
    with pytest.raises(ValueError, match='J'):
        VehicleConfig(J=(0.1, 0.1))


def test_thrust_model_shared_with_companion():
    veh, _ = make(hover_thrust=0.4)
    assert veh.thrust_model == ThrustModel.from_hover_thrust(0.4, MASS, G)


def test_cli_help():
    out = subprocess.run([sys.executable, '-m', 'quad_geometric_control.sim.vehicle_endpoint',
                          '--help'], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and '--offboard-loss-action' in out.stdout and 'Not PX4' in out.stdout


def test_telemetry_carries_the_estimate_error_and_the_truth_by_default():
    """estimate_error biases what LOCAL_POSITION_NED and ODOMETRY report (the estimate of
    PX4's EKF2); the plant, and the vehicle's own state, stay the truth."""
    from quad_geometric_control.core.plant.disturbances import DisturbanceConfig
    db, dv = (0.1, -0.2, 0.05), (0.15, 0.0, -0.07)
    for err, off_b, off_v in ((DisturbanceConfig(), (0.0,) * 3, (0.0,) * 3),
                              (DisturbanceConfig(position_bias_ned=db, velocity_bias_ned=dv),
                               db, dv)):
        veh, comp = make(estimate_error=err)
        veh.run_for(1.0)                                   # disarmed, on the ground
        assert np.all(veh.state.b == 0.0) and np.all(veh.state.v == 0.0)
        msgs = comp.received()
        lp = [m for m in msgs if m.get_type() == 'LOCAL_POSITION_NED'][-1]
        np.testing.assert_allclose([lp.x, lp.y, lp.z], off_b, atol=1e-6)   # float32 fields
        np.testing.assert_allclose([lp.vx, lp.vy, lp.vz], off_v, atol=1e-6)
        od = [m for m in msgs if m.get_type() == 'ODOMETRY'][-1]
        np.testing.assert_allclose([od.x, od.y, od.z], off_b, atol=1e-6)
        np.testing.assert_allclose([od.vx, od.vy, od.vz], off_v, atol=1e-6)
