"""Byte-level tests: every message our MAVLink layer emits decodes, with an independent
pymavlink parser, to exactly the fields intended."""
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as common2
from scipy.spatial.transform import Rotation

from quad_geometric_control.mavlink import messages as M
from quad_geometric_control.mavlink import px4
from quad_geometric_control.mavlink.connection import MavlinkLink
from quad_geometric_control.mavlink.setpoints import (
    TYPE_MASK_ATTITUDE_THRUST, TYPE_MASK_BODY_RATES_THRUST, ThrustModel,
    attitude_thrust_setpoint, body_rates_thrust_setpoint)
from quad_geometric_control.sim.testing import memory_pipe
from quad_geometric_control.sim.vehicle_endpoint import VehicleConfig, VehicleEndpoint

F32 = 1e-6  # MAVLink floats are float32


def decode(buf: bytes):
    """Parse packed bytes with a fresh, independent parser of pymavlink's MAVLink 2 common
    dialect (mavutil's default module is the MAVLink 1 'all' dialect, which cannot carry
    message ids above 255 such as ODOMETRY = 331)."""
    p = common2.MAVLink(None)
    msgs = p.parse_buffer(buf)
    assert msgs is not None and len(msgs) == 1, msgs
    assert msgs[0].get_type() != 'BAD_DATA'
    return msgs[0]


def pack(msg, src=(1, 191)) -> bytes:
    return msg.pack(common2.MAVLink(None, srcSystem=src[0], srcComponent=src[1]))


def test_heartbeat_onboard_controller():
    m = decode(pack(M.heartbeat_onboard()))
    assert m.get_type() == 'HEARTBEAT'
    assert m.type == common2.MAV_TYPE_ONBOARD_CONTROLLER == 18
    assert m.autopilot == common2.MAV_AUTOPILOT_INVALID == 8
    assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 191)
    assert m.mavlink_version == 3


@pytest.mark.parametrize('arm,force,p1,p2', [(True, False, 1.0, 0.0), (False, False, 0.0, 0.0),
                                              (False, True, 0.0, 21196.0)])
def test_arm_disarm(arm, force, p1, p2):
    m = decode(pack(M.arm_disarm(1, 1, arm, force=force)))
    assert m.get_type() == 'COMMAND_LONG'
    assert m.command == 400 == common2.MAV_CMD_COMPONENT_ARM_DISARM
    assert (m.target_system, m.target_component) == (1, 1)
    assert (m.param1, m.param2) == (p1, p2)
    assert (m.param3, m.param4, m.param5, m.param6, m.param7) == (0, 0, 0, 0, 0)


def test_do_set_mode_offboard_is_main_mode_not_packed_word():
    m = decode(pack(M.do_set_mode(1, 1, px4.MAIN_MODE_OFFBOARD)))
    assert m.command == 176 == common2.MAV_CMD_DO_SET_MODE
    assert m.param1 == common2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED == 1
    assert m.param2 == 6.0
    assert m.param3 == 0.0
    assert m.param2 != px4.OFFBOARD.custom_mode  # 0x00060000 would be a silent no-op in PX4


def test_do_set_mode_hold_sub_mode():
    m = decode(pack(M.do_set_mode(1, 1, px4.HOLD.main, px4.HOLD.sub)))
    assert (m.param1, m.param2, m.param3) == (1.0, 4.0, 3.0)


@pytest.mark.parametrize('rate,interval', [(50.0, 20000.0), (30.0, 1e6 / 30.0), (0.0, -1.0),
                                           (None, 0.0)])
def test_set_message_interval(rate, interval):
    m = decode(pack(M.set_message_interval(1, 1, common2.MAVLINK_MSG_ID_ODOMETRY, rate)))
    assert m.command == 511
    assert m.param1 == 331.0
    assert m.param2 == pytest.approx(interval, rel=1e-7)


def test_command_long_rejects_bad_params():
    with pytest.raises(ValueError, match='at most 7'):
        M.command_long(1, 1, 400, [0.0] * 8)
    with pytest.raises(ValueError, match='main_mode'):
        M.do_set_mode(1, 1, px4.OFFBOARD.custom_mode)


def test_timesync_fields():
    m = decode(pack(M.timesync(0, 123456789012)))
    assert (m.tc1, m.ts1) == (0, 123456789012)


def test_attitude_setpoint_bytes():
    R_d = Rotation.from_euler('ZYX', [0.7, 0.2, -0.1]).as_matrix()
    tm = ThrustModel.from_hover_thrust(0.5, 4.34)
    sp = attitude_thrust_setpoint(R_d, 4.34 * 9.81 * 1.2, tm, target_system=1,
                                  target_component=1, time_boot_ms=123456)
    m = decode(pack(sp.message))
    assert m.get_type() == 'SET_ATTITUDE_TARGET'
    assert (m.target_system, m.target_component, m.time_boot_ms) == (1, 1, 123456)
    assert m.type_mask == TYPE_MASK_ATTITUDE_THRUST == 0b0000_0111
    assert not m.type_mask & common2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
    assert not m.type_mask & common2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
    q_xyzw = Rotation.from_matrix(R_d).as_quat()
    expected = np.r_[q_xyzw[3], q_xyzw[:3]] * np.sign(q_xyzw[3])     # [w, x, y, z], w >= 0
    np.testing.assert_allclose(m.q, expected, atol=F32)
    assert m.thrust == pytest.approx(0.6, abs=F32)
    assert 0.0 <= m.thrust <= 1.0


def test_attitude_quaternion_order_on_a_pure_roll():
    # +30° about body x (FRD forward): q = [cos 15°, sin 15°, 0, 0] in PX4's [w, x, y, z]
    R_d = Rotation.from_euler('x', 30, degrees=True).as_matrix()
    sp = attitude_thrust_setpoint(R_d, 10.0, ThrustModel.linear(40.0), target_system=1,
                                  target_component=1, time_boot_ms=0)
    m = decode(pack(sp.message))
    np.testing.assert_allclose(m.q, [math.cos(math.radians(15)), math.sin(math.radians(15)), 0, 0],
                               atol=F32)
    assert m.thrust == pytest.approx(0.25, abs=F32)


def test_body_rates_setpoint_bytes():
    sp = body_rates_thrust_setpoint([0.1, -0.2, 0.3], 100.0, ThrustModel.linear(80.0),
                                    target_system=1, target_component=1, time_boot_ms=7)
    m = decode(pack(sp.message))
    assert m.type_mask == TYPE_MASK_BODY_RATES_THRUST == 0b1000_0000
    assert not m.type_mask & (common2.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                              | common2.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                              | common2.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)
    np.testing.assert_allclose([m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate],
                               [0.1, -0.2, 0.3], atol=F32)
    np.testing.assert_allclose(m.q, [1, 0, 0, 0])
    assert m.thrust == 1.0 and sp.thrust_saturated


def _link_with_vehicle():
    """A link that has discovered a vehicle over an in-memory pipe; returns (link, far end)."""
    near, far = memory_pipe()
    link = MavlinkLink(None, connection=near, timesync_period_s=0.0, stream_rates_hz={}).open(now=0.0)
    vmav = common2.MAVLink(far, srcSystem=1, srcComponent=1)
    vmav.send(common2.MAVLink_heartbeat_message(2, 12, 1, px4.HOLD.custom_mode, 3, 3))
    link.poll(0.0)
    assert link.target_system == 1
    return link, far


def test_every_message_the_link_sends_decodes_as_intended():
    link, far = _link_with_vehicle()
    far.sent.clear()
    start = len(near_sent := link._conn.sent)
    link.arm()
    link.set_mode_offboard()      # different command ids: both in flight at once
    link.request_message_interval('ATTITUDE_QUATERNION', 50.0)
    link.send_setpoint(attitude_thrust_setpoint(np.eye(3), 21.0, ThrustModel.linear(42.0),
                                                target_system=1, target_component=1,
                                                time_boot_ms=link.time_boot_ms()))
    out = [decode(b) for b in near_sent[start:]]
    assert [m.get_type() for m in out] == ['COMMAND_LONG'] * 3 + ['SET_ATTITUDE_TARGET']
    for m in out:
        assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 191)
        assert (m.target_system, m.target_component) == (1, 1)
    assert (out[0].command, out[0].param1) == (400, 1.0)
    assert (out[1].command, out[1].param1, out[1].param2) == (176, 1.0, 6.0)
    assert (out[2].command, out[2].param1, out[2].param2) == (511, 31.0, 20000.0)
    assert out[3].thrust == pytest.approx(0.5) and out[3].type_mask == 7


def test_vehicle_heartbeat_and_odometry_bytes():
    near, far = memory_pipe()
    veh = VehicleEndpoint(VehicleConfig(initial_mode=px4.HOLD), connection=near).open()
    veh.step()
    msgs = [decode(b) for b in near.sent]
    hb = next(m for m in msgs if m.get_type() == 'HEARTBEAT')
    assert (hb.type, hb.autopilot) == (common2.MAV_TYPE_QUADROTOR, common2.MAV_AUTOPILOT_PX4)
    assert hb.base_mode & common2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & common2.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == (4 << 16) | (3 << 24)
    assert px4.unpack_custom_mode(hb.custom_mode) == (4, 3)
    odo = next(m for m in msgs if m.get_type() == 'ODOMETRY')
    assert (odo.frame_id, odo.child_frame_id) == (common2.MAV_FRAME_LOCAL_NED,) * 2
    np.testing.assert_allclose(odo.q, [1, 0, 0, 0])
    assert odo.time_usec == pytest.approx(veh.vehicle_time() * 1e6, abs=1)


def test_signed_packets_verify_with_the_key_only():
    key = bytes(range(32))
    near, far = memory_pipe()
    link = MavlinkLink(None, connection=near, signing_key=key).open(now=0.0)
    link.poll(0.0)                                  # sends our heartbeat, signed
    raw = near.sent[-1]
    assert raw[0] == 0xFD and raw[2] & 0x01        # MAVLink 2, IFLAG_SIGNED
    good = common2.MAVLink(None)
    good.signing.secret_key = key
    good.signing.allow_unsigned_callback = lambda *_: False
    assert good.parse_buffer(raw)[0].get_type() == 'HEARTBEAT'
    bad = common2.MAVLink(None)
    bad.robust_parsing = True
    bad.signing.secret_key = bytes(32)
    bad.signing.allow_unsigned_callback = lambda *_: False
    assert bad.parse_buffer(raw)[0].get_type() == 'BAD_DATA'
