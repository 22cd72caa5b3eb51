"""The mavlink_bridge node against the PX4-like VehicleEndpoint over real UDP on loopback.

Real time: the vehicle runs in its wall-clock thread (250 Hz) in this process; the bridge
node and a probe node (the test's stand-in for the position stage: an altitude PD on
``odom`` → hover ``attitude_target`` with R_d = I) spin in-process on their own Context.
"""
from __future__ import annotations

import importlib.util
import time

import numpy as np
import pytest
import rclpy
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from trajectory_msgs.msg import MultiDOFJointTrajectory

from graph_util import fresh_domain_id
from quad_geometric_control.core.types import AttitudeTarget
from quad_geometric_control.mavlink import px4
from quad_geometric_control.mavlink.offboard import OffboardState
from quad_geometric_control.sim.testing import free_udp_port
from quad_geometric_control.sim.vehicle_endpoint import VehicleConfig, VehicleEndpoint
from quad_geometric_control.ros.wire import conversions as cv
from quad_geometric_control.ros.wire import qos
from quad_geometric_control.ros.mavlink_bridge_node import MavlinkBridgeNode

pytestmark = pytest.mark.slow   # real-time MAVLink flights of the bridge

MASS, G = 4.34, 9.81
Z_UP = 1.0            # ENU altitude the probe holds, m
# Measured here: max |z - Z_UP| over the 2 s hold window after a 3.5 s climb-and-settle is
# 1.4 mm (attitude) / 1.1 mm (body_rates), odom and vehicle alike. The tolerance is ~35x
# that: real-time jitter on a loaded machine must not fail the test; a wrong thrust map,
# frame or sign (the vehicle would not reach 1 m, or would fly away) would, by far.
HOLD_TOL_M = 0.05
# How long the start sequence may take: the health gate alone needs settle_s = 3 s of a
# still estimate, then prestream (1 s), OFFBOARD and arming; the rest is room for a loaded
# machine (a 3 s stall of this one-process rig was seen at a load of 6 on 2 cores).
ACTIVE_WAIT_S = 30.0


@pytest.fixture
def ctx():
    c = Context()
    rclpy.init(context=c, domain_id=fresh_domain_id())
    yield c
    c.try_shutdown()        # a bridge ending its run shuts its context down itself


class Probe:
    """Publishes attitude_target at 50 Hz (altitude PD on the latest odom, gains kp s⁻²,
    kd s⁻¹), records odom."""

    def __init__(self, ctx, kp=3.0, kd=3.0):
        self.kp, self.kd = kp, kd
        self.node = rclpy.create_node('probe', context=ctx)
        self.pub = self.node.create_publisher(MultiDOFJointTrajectory, 'attitude_target',
                                              qos.STATE)
        self.odom: list[Odometry] = []
        self.node.create_subscription(Odometry, 'odom', self.odom.append, qos.STATE)
        self.node.create_timer(0.02, self._publish)
        self.sent = 0

    def _publish(self):
        az = 0.0
        if self.odom:
            s = cv.state_from_odom(self.odom[-1])         # NED/FRD
            az = -self.kp * (s.b[2] + Z_UP) - self.kd * s.v[2]    # z_d NED = -Z_UP
        # φ̄_c = m(g e3 - a) NED, so that f = e3ᵀRᵀφ̄_c = m g at level hover
        phi_c = np.array([0.0, 0.0, MASS * (G - az)])
        tgt = AttitudeTarget(R_d=np.eye(3), Omega_d=np.zeros(3), dOmega_d=np.zeros(3),
                             phi_c=phi_c, f=0.0, t=0.0)
        now = self.node.get_clock().now().nanoseconds
        self.pub.publish(cv.attitude_target_msg(tgt, np.array([0.0, 0.0, -Z_UP]), MASS, now))
        self.sent += 1


def spin_for(ex, pred, timeout_s: float) -> bool:
    """Spin ``ex`` until ``pred()`` or the time-out; returns ``pred()``."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not pred():
        ex.spin_once(timeout_sec=0.005)
    return pred()


def tear_down(ex, veh, bridge, probe) -> None:
    veh.close()
    ex.remove_node(bridge)
    ex.remove_node(probe.node)
    bridge.destroy_node()
    probe.node.destroy_node()
    ex.shutdown()


def _bridge_and_vehicle(ctx, vehicle=None, probe_gains=(3.0, 3.0), **params):
    port = free_udp_port()
    veh = VehicleEndpoint(VehicleConfig(url=f'udpout:127.0.0.1:{port}',
                                        **{'hover_thrust': 0.5, **(vehicle or {})}))
    params = {'hover_thrust': 0.5, **params}
    bridge = MavlinkBridgeNode(context=ctx, parameter_overrides=[
        Parameter('url', value=f'udpin:127.0.0.1:{port}')]
        + [Parameter(k, value=v) for k, v in params.items()])
    probe = Probe(ctx, *probe_gains)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(bridge)
    ex.add_node(probe.node)
    return ex, veh, bridge, probe


@pytest.mark.parametrize('mode', ['attitude', 'body_rates'])
def test_bridge_arms_offboard_publishes_enu_odom_and_holds_altitude(ctx, mode):
    t_start = time.monotonic()
    ex, veh, bridge, probe = _bridge_and_vehicle(ctx, mode=mode, thrust_model='hover',
                                                 kappa=2.0)
    assert not bridge.run.link.is_open                         # no network I/O in the constructor
    veh.start()
    try:
        def spin_until(pred, timeout):
            return spin_for(ex, pred, timeout)

        assert spin_until(lambda: bridge.run.ctl.state == OffboardState.ACTIVE, ACTIVE_WAIT_S), \
            (bridge.run.ctl.state, bridge.run.ctl.reason)
        t_active = time.monotonic() - t_start
        assert veh.armed and veh.mode == px4.OFFBOARD
        assert bridge.run.link.vehicle.armed and bridge.run.link.vehicle.in_offboard

        spin_until(lambda: False, 3.5)                     # climb to Z_UP and settle
        n0 = len(probe.odom)
        z_odom, z_veh = [], []
        # 2 s of hold, and at least 50 odometry messages (~50 Hz telemetry: 2 s on a quiet
        # machine; how fast they come under load is not what this test checks)
        end, cap = time.monotonic() + 2.0, time.monotonic() + 30.0
        while time.monotonic() < end or (len(probe.odom) - n0 <= 50
                                         and time.monotonic() < cap):
            ex.spin_once(timeout_sec=0.005)
            z_veh.append(-veh.state.b[2])
        z_odom = [m.pose.pose.position.z for m in probe.odom[n0:]]
        assert len(z_odom) > 50
        # ENU: z up, matches the vehicle's NED altitude with the sign flipped
        assert abs(np.mean(z_odom) - np.mean(z_veh)) < 0.05
        assert min(z_odom) > 0.5
        err_odom = max(abs(z - Z_UP) for z in z_odom)
        err_veh = max(abs(z - Z_UP) for z in z_veh)
        print(f'\n[{mode}] active after {t_active:.2f} s; hold max|z-{Z_UP}| '
              f'odom {err_odom:.4f} m, vehicle {err_veh:.4f} m; '
              f'setpoint rate {bridge.run.ctl.measured_rate_hz():.1f} Hz; '
              f'odom msgs {len(z_odom)}')
        assert err_veh < HOLD_TOL_M and err_odom < HOLD_TOL_M
        assert veh.mode == px4.OFFBOARD and bridge.run.ctl.state == OffboardState.ACTIVE
        # PX4 needs > 2 Hz to stay in OFFBOARD; the rate reached on the wall clock
        # (nominal 50 Hz) depends on the load and is a benchmark figure, not asserted
        assert bridge.run.ctl.measured_rate_hz() > 2.0
    finally:
        tear_down(ex, veh, bridge, probe)
    assert not bridge.run.link.is_open


def test_velocity_filter_removes_an_estimators_velocity_bias_from_odom(ctx):
    """The test vehicle's estimate has a constant velocity error δv (PX4's EKF2 on SIH:
    0.07–0.16 m/s against its own position derivative). With ``velocity_filter_hz`` 1 Hz
    the bridge learns δv from the position (core/velocity_filter.py: the error decays as
    (1 + ω t) e^(−ω t), ω = 2π s⁻¹: ~1e-7 of δv 3 s after the flight starts) and ``odom``'s
    velocity is the vehicle's true one; the stats report the correction."""
    from quad_geometric_control.core.plant.disturbances import DisturbanceConfig
    dv = np.array([0.15, -0.1, 0.05])                              # NED
    ex, veh, bridge, probe = _bridge_and_vehicle(
        ctx, vehicle={'estimate_error': DisturbanceConfig(velocity_bias_ned=tuple(dv))},
        thrust_model='hover', velocity_filter_hz=1.0)
    veh.start()
    try:
        assert spin_for(ex, lambda: bridge.run.ctl.state == OffboardState.ACTIVE,
                        ACTIVE_WAIT_S), (bridge.run.ctl.state, bridge.run.ctl.reason)
        spin_for(ex, lambda: False, 4.0)
        n0 = len(probe.odom)
        v_true = []
        end = time.monotonic() + 1.5
        while time.monotonic() < end or len(probe.odom) - n0 < 30:
            ex.spin_once(timeout_sec=0.005)
            v_true.append(veh.state.v.copy())
        v_odom = np.mean([cv.state_from_odom(m).v for m in probe.odom[n0:]], axis=0)
        # a hover: the true velocity is ~0; the unfiltered odom would carry δv (0.19 m/s)
        assert np.linalg.norm(v_odom - np.mean(v_true, axis=0)) < 0.02
        corr = bridge.run.stats()['velocity_filter']['correction_ned_m_s']
        np.testing.assert_allclose(corr, dv, atol=0.01)
    finally:
        tear_down(ex, veh, bridge, probe)


def test_hover_thrust_estimate_holds_altitude_on_gz_x500_like_motors(ctx):
    """The test vehicle with gz_x500-like motors (thrust ∝ ω², ω = 150 + 850 u rad/s:
    hovering at u = 0.60) and a bridge that knows the curve but starts from PX4's default
    MPC_THR_HOVER 0.5: c(0.5)/c(0.6) = 0.759, 24 % of the force missing, so a PD with the
    position loop's gains per unit mass (P/m = 8.76 s⁻², L_v/m = 5.76 s⁻¹; no integral
    action, as eq. 17) would hold g (1/0.759 − 1)/8.76 = 0.36 m low. With
    ``hover_thrust_estimate`` the bridge learns u_h in flight (PX4's hover-thrust EKF,
    core/thrust.py) and holds the altitude within 2 cm (the issue's target): an estimate
    within 0.005 of 0.60 leaves g·|Δc/c|/8.76 ≤ 1.5 cm (c'/c = 2.58 per unit u there)."""
    from quad_geometric_control.core.thrust import ThrustCurve
    ex, veh, bridge, probe = _bridge_and_vehicle(
        ctx, vehicle={'hover_thrust': 0.60, 'thrust_curve': ThrustCurve.rotor_speed(150.0, 1000.0)},
        probe_gains=(8.76, 5.76), thrust_model='hover', thrust_curve='rotor_speed',
        thrust_curve_omega=[150.0, 1000.0], hover_thrust_estimate=True)
    veh.start()
    try:
        assert spin_for(ex, lambda: bridge.run.ctl.state == OffboardState.ACTIVE,
                        ACTIVE_WAIT_S), (bridge.run.ctl.state, bridge.run.ctl.reason)
        cal = bridge.run.thrust_cal
        t0 = time.monotonic()
        assert spin_for(ex, lambda: abs(cal.hover_thrust - 0.60) < 0.005, 40.0), cal.summary()
        t_learn = time.monotonic() - t0
        spin_for(ex, lambda: False, 2.0)              # the altitude follows the estimate
        z = []
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.005)
            z.append(-veh.state.b[2])
        err = max(abs(zz - Z_UP) for zz in z)
        print(f'\nhover thrust {cal.hover_thrust:.4f} (true 0.60) after {t_learn:.1f} s; '
              f'hold max|z-{Z_UP}| {err:.4f} m')
        assert err < 0.02
    finally:
        tear_down(ex, veh, bridge, probe)


def test_operator_services_start_resume_stop(ctx):
    """``~/start``, ``~/resume``, ``~/stop`` (std_srvs/Trigger): start with autostart off;
    after the pilot takes the vehicle out of OFFBOARD the bridge yields and stays out
    until ``~/resume``; a request the state does not allow answers success=False with the
    reason; ``~/stop`` stops the stream."""
    from std_srvs.srv import Trigger
    ex, veh, bridge, probe = _bridge_and_vehicle(ctx, autostart=False)
    clients = {n: probe.node.create_client(Trigger, f'/mavlink_bridge/{n}')
               for n in ('start', 'resume', 'stop')}
    veh.start()

    def spin_until(pred, timeout):
        return spin_for(ex, pred, timeout)

    def call(name):
        assert spin_until(lambda: clients[name].service_is_ready(), 5.0), name
        fut = clients[name].call_async(Trigger.Request())
        assert spin_until(fut.done, 5.0), name
        return fut.result()

    try:
        spin_until(lambda: False, 1.0)
        assert bridge.run.ctl.state == OffboardState.IDLE and not veh.armed   # no autostart
        r = call('resume')
        assert not r.success and 'resume() in state idle' in r.message
        assert call('start').success
        assert spin_until(lambda: bridge.run.ctl.state == OffboardState.ACTIVE, ACTIVE_WAIT_S), \
            bridge.run.ctl.reason
        veh.force_mode(px4.HOLD)                                    # the pilot takes over
        assert spin_until(lambda: bridge.run.ctl.state == OffboardState.YIELDED, 4.0)
        spin_until(lambda: False, 1.5)
        assert veh.mode == px4.HOLD and bridge.run.ctl.state == OffboardState.YIELDED  # no fight
        r = call('resume')
        assert r.success, r.message
        assert spin_until(lambda: bridge.run.ctl.state == OffboardState.ACTIVE, ACTIVE_WAIT_S), \
            bridge.run.ctl.reason
        assert veh.mode == px4.OFFBOARD
        assert call('stop').success and bridge.run.ctl.state == OffboardState.STOPPED
        sent = bridge.run.ctl.setpoints_sent     # (targets kept coming until the stop was served)
        spin_until(lambda: False, 0.5)
        assert bridge.run.ctl.setpoints_sent == sent                    # nothing streamed after
        r = call('stop')
        assert not r.success and 'not streaming' in r.message
    finally:
        tear_down(ex, veh, bridge, probe)


def test_run_ends_without_a_mode_request_when_the_pilot_took_over(ctx):
    """duration > 0: the pilot takes the vehicle before the end; the bridge ends the run
    with status 3 and does not send end_action (it would take the vehicle back)."""
    ex, veh, bridge, probe = _bridge_and_vehicle(ctx, duration=30.0, end_action='land')
    veh.start()
    try:
        assert spin_for(ex, lambda: bridge.run.ctl.state == OffboardState.ACTIVE, ACTIVE_WAIT_S)
        veh.force_mode(px4.HOLD)
        assert spin_for(ex, lambda: not ctx.ok(), 6.0), bridge.run.ctl.state
        assert bridge.exit_status == 3
        time.sleep(0.5)
        assert veh.mode == px4.HOLD                  # not LAND: no request was sent
        assert bridge.run.active_s(time.monotonic()) < 30.0
    finally:
        tear_down(ex, veh, bridge, probe)


def test_run_ends_with_the_confirmed_end_action_after_its_active_time(ctx):
    ex, veh, bridge, probe = _bridge_and_vehicle(ctx, duration=1.5, end_action='hold')
    veh.start()
    try:
        assert spin_for(ex, lambda: bridge.run.ctl.state == OffboardState.ACTIVE, ACTIVE_WAIT_S)
        t_active = time.monotonic()
        assert spin_for(ex, lambda: not ctx.ok(), 10.0), bridge.run.ctl.state
        assert bridge.exit_status == 0 and veh.mode == px4.HOLD
        assert time.monotonic() - t_active >= 1.5    # the whole duration was flown
    finally:
        tear_down(ex, veh, bridge, probe)


def test_a_malformed_attitude_target_is_counted_and_dropped(ctx):
    """The bridge reads attitude_target's CDR itself (wire/cdr.py): bytes that are not one
    are rejected (counted, logged), nothing reaches the offboard controller."""
    bridge = MavlinkBridgeNode(context=ctx, parameter_overrides=[
        Parameter('url', value=f'udpin:127.0.0.1:{free_udp_port()}')])
    try:
        sub = next(s for s in bridge.subscriptions if s.topic_name.endswith('attitude_target'))
        sub.callback(b'\x00\x01\x00\x00' + bytes(range(40)))      # a truncated message
        assert bridge.run.targets_rejected == 1 and bridge.run.ctl.command is None
    finally:
        bridge.destroy_node()


def test_a_link_that_cannot_open_is_exit_status_2(ctx):
    import socket
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(('127.0.0.1', 0))
    try:
        bridge = MavlinkBridgeNode(context=ctx, parameter_overrides=[
            Parameter('url', value=f'udpin:127.0.0.1:{busy.getsockname()[1]}')])
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(bridge)
        assert spin_for(ex, lambda: not ctx.ok(), 5.0)
        assert bridge.exit_status == 2 and not bridge.run.link.is_open
        ex.remove_node(bridge)
        bridge.destroy_node()
        ex.shutdown()
    finally:
        busy.close()


def test_stale_or_future_targets_are_not_sent(ctx):
    ex, veh, bridge, probe = _bridge_and_vehicle(ctx, autostart=False)
    veh.start()
    try:
        assert spin_for(ex, lambda: bridge.run.link.latest is not None, 5.0)
        tgt = AttitudeTarget(R_d=np.eye(3), Omega_d=np.zeros(3), dOmega_d=np.zeros(3),
                             phi_c=np.array([0.0, 0.0, MASS * G]), f=0.0, t=0.0)
        # the probe's own 50 Hz targets are stamped now and accepted
        assert spin_for(ex, lambda: bridge.run.ctl.command is not None, 3.0)
        for t in probe.node.timers:      # then only ours, one at a time: the bridge keeps
            t.cancel()                   # the newest target only (a history of one)
        spin_for(ex, lambda: False, 0.2)
        for k, offset_s in enumerate((-2.0, +2.0)):
            now = bridge.get_clock().now().nanoseconds
            probe.pub.publish(cv.attitude_target_msg(tgt, np.zeros(3), MASS,
                                                     now + int(offset_s * 1e9)))
            assert spin_for(ex, lambda: bridge.run.targets_rejected >= k + 1, 3.0)
        spin_for(ex, lambda: False, 0.3)
        assert bridge.run.targets_rejected == 2
    finally:
        tear_down(ex, veh, bridge, probe)


def test_bridge_publishes_odometry_in_its_world_frame_and_rejects_targets_in_another(
        ctx, capfd):
    """world_frame: odom — the bridge's odometry from PX4 carries it (and its TF where
    tf2_msgs is importable; otherwise one info line says TF is off and why); an
    attitude target in map is rejected with the reason, one in odom is taken."""
    ex, veh, bridge, probe = _bridge_and_vehicle(ctx, autostart=False, world_frame='odom')
    for t in probe.node.timers:          # the probe's own targets (map) would be rejected
        t.cancel()
    veh.start()
    try:
        assert spin_for(ex, lambda: len(probe.odom) >= 3, 10.0)
        assert {(m.header.frame_id, m.child_frame_id) for m in probe.odom} == \
            {('odom', 'base_link')}
        cv.state_from_odom(probe.odom[-1], 'odom')
        tgt = AttitudeTarget(R_d=np.eye(3), Omega_d=np.zeros(3), dOmega_d=np.zeros(3),
                             phi_c=np.array([0.0, 0.0, MASS * G]), f=0.0, t=0.0)
        now = bridge.get_clock().now().nanoseconds
        probe.pub.publish(cv.attitude_target_msg(tgt, np.zeros(3), MASS, now, 'map'))
        assert spin_for(ex, lambda: bridge.run.targets_rejected >= 1, 3.0)
        assert bridge.run.ctl.command is None
        now = bridge.get_clock().now().nanoseconds
        probe.pub.publish(cv.attitude_target_msg(tgt, np.zeros(3), MASS, now, 'odom'))
        assert spin_for(ex, lambda: bridge.run.ctl.command is not None, 3.0)
        assert bridge.run.targets_rejected == 1
        err = capfd.readouterr().err
        assert "attitude_target.header.frame_id must be 'odom', got 'map'" in err, err
        tf_off = [ln for ln in err.splitlines() if 'TF off' in ln]
        if importlib.util.find_spec('tf2_msgs') is None:
            assert len(tf_off) == 1 and 'tf2_msgs is not importable' in tf_off[0], err
        else:
            assert tf_off == []
    finally:
        tear_down(ex, veh, bridge, probe)
