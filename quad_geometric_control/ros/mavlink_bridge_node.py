"""ROS bridge to a PX4 vehicle over MAVLink: ``attitude_target`` in, ``odom`` out.

A thin node on the ROS-free layer in :mod:`quad_geometric_control.mavlink`:

* a :class:`MavlinkLink` to the vehicle (``url``), opened in a one-shot timer after
  construction (no network I/O in the constructor);
* an :class:`OffboardController` that pre-streams, requests OFFBOARD, arms
  (``autostart``) and streams SET_ATTITUDE_TARGET at ``setpoint_rate_hz``;
* a steady-clock timer (PX4 runs in real time, so never sim time) that polls the link
  and updates the controller;
* telemetry → ``odom`` (nav_msgs/Odometry ENU/FLU, stamped with the node clock's now);
* ``attitude_target`` → f = e3ᵀRᵀφ̄_c (eq. 18, R from the latest telemetry) and either
  the attitude R_d (``mode: attitude``) or the kinematic body-rate command
  Ω = QᵀΩ_d − κ z_K(Q), Q = R_dᵀR (``mode: body_rates``).
"""
from __future__ import annotations

import math
import time

import numpy as np
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from nav_msgs.msg import Odometry
from trajectory_msgs.msg import MultiDOFJointTrajectory

from ..core.attitude_control import AttitudeGains, kinematic_rate_command
from ..core.position_control import thrust_magnitude
from ..mavlink.connection import MavlinkLink, TelemetrySample
from ..mavlink.offboard import OffboardConfig, OffboardController, OffboardState
from ..mavlink.setpoints import ThrustModel
from . import conversions as cv
from . import qos
from .node_base import run_node

_STR = ParameterType.PARAMETER_STRING
_DBL = ParameterType.PARAMETER_DOUBLE
_BOOL = ParameterType.PARAMETER_BOOL
_DARR = ParameterType.PARAMETER_DOUBLE_ARRAY

# name, default, type, description
PARAMETERS = (
    ('url', 'udpin:127.0.0.1:14540', _STR, 'mavutil connection string of the vehicle link'),
    ('mode', 'attitude', _STR, "setpoint kind: 'attitude' or 'body_rates'"),
    ('setpoint_rate_hz', 50.0, _DBL, 'SET_ATTITUDE_TARGET stream rate [Hz]'),
    ('thrust_model', 'hover', _STR, "'linear' (thrust_max_N) or 'hover' (hover_thrust)"),
    ('thrust_max_N', 85.0, _DBL, 'linear thrust model: force at normalised thrust 1 [N]'),
    ('hover_thrust', 0.5, _DBL, 'hover thrust model: normalised thrust at hover (0..1)'),
    ('vehicle.mass', 4.34, _DBL, 'vehicle mass m [kg]'),
    ('vehicle.gravity', 9.81, _DBL, 'gravitational acceleration g [m/s^2]'),
    ('kappa', 0.04, _DBL, 'body_rates mode: gain kappa of the kinematic stage [1/s]'),
    ('p', 4.0 / 3.0, _DBL, 'body_rates mode: exponent p'),
    ('K', [1.2, 1.1, 1.0], _DARR, 'body_rates mode: diagonal of K, k1 > k2 > k3 >= 1'),
    ('signing_key_file', '', _STR, 'file with the 32-byte MAVLink 2 signing key (empty: off)'),
    ('autostart', True, _BOOL, 'run the start sequence (pre-stream, OFFBOARD, arm)'),
)


class MavlinkBridgeNode(Node):
    def __init__(self, **kwargs):
        super().__init__('mavlink_bridge', **kwargs)
        for name, default, typ, desc in PARAMETERS:
            self.declare_parameter(name, default,
                                   ParameterDescriptor(type=typ, description=desc, read_only=True))
        gp = lambda n: self.get_parameter(n).value  # noqa: E731
        self.mode = gp('mode')
        if self.mode not in ('attitude', 'body_rates'):
            raise ValueError(f"mode must be 'attitude' or 'body_rates', got {self.mode!r}")
        rate = float(gp('setpoint_rate_hz'))
        if not (math.isfinite(rate) and rate > 0.0):
            raise ValueError(f'setpoint_rate_hz must be > 0, got {rate}')
        self.mass = float(gp('vehicle.mass'))
        self.g = float(gp('vehicle.gravity'))
        kind = gp('thrust_model')
        if kind == 'linear':
            self.thrust_model = ThrustModel.linear(float(gp('thrust_max_N')))
        elif kind == 'hover':
            self.thrust_model = ThrustModel.from_hover_thrust(float(gp('hover_thrust')),
                                                              self.mass, self.g)
        else:
            raise ValueError(f"thrust_model must be 'linear' or 'hover', got {kind!r}")
        self.f_max = self.thrust_model.f_max
        self.gains = AttitudeGains(K=tuple(float(k) for k in gp('K')), kappa=float(gp('kappa')),
                                   p=float(gp('p')))
        key_file = gp('signing_key_file') or None
        self.autostart = bool(gp('autostart'))

        self.link = MavlinkLink(gp('url'), signing_key_file=key_file,
                                clock=time.monotonic)
        self.ctl = OffboardController(self.link, self.thrust_model,
                                      OffboardConfig(setpoint_rate_hz=rate),
                                      on_state_change=self._on_state_change)
        self.link.add_state_listener(self._on_telemetry)

        self.pub_odom = self.create_publisher(Odometry, 'odom', qos.STATE)
        self.create_subscription(MultiDOFJointTrajectory, 'attitude_target', self._on_target,
                                 qos.STATE)
        self.targets_rejected = 0
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._open_timer = self.create_timer(0.0, self._open, clock=self._steady)
        self._tick_timer = None
        self._period = 1.0 / rate

    # ------------------------------------------------------------------ life cycle
    def _open(self) -> None:
        self._open_timer.cancel()
        self.destroy_timer(self._open_timer)
        now = time.monotonic()
        try:
            self.link.open(now)
        except OSError as exc:
            self.get_logger().error(f'cannot open {self.link.url}: {exc}')
            return
        self.get_logger().info(f'MAVLink link open on {self.link.url} (mode {self.mode})')
        if self.autostart:
            self.ctl.start(now)
        self._tick_timer = self.create_timer(self._period, self._tick, clock=self._steady)

    def _tick(self) -> None:
        now = time.monotonic()
        self.link.poll(now)
        self.ctl.update(now)

    def on_shutdown(self) -> None:
        if self.link.is_open:
            if self.ctl.state not in (OffboardState.IDLE, OffboardState.STOPPED):
                self.ctl.stop(time.monotonic(), 'node shutdown')
            self.link.close()

    def destroy_node(self):
        self.on_shutdown()
        return super().destroy_node()

    # ------------------------------------------------------------------ callbacks
    def _on_state_change(self, old, new, reason) -> None:
        if not self.context.ok():       # shutting down after the context: rosout is gone
            print(f'[mavlink_bridge] offboard: {old.value} -> {new.value} ({reason})')
            return
        self.get_logger().info(f'offboard: {old.value} -> {new.value} ({reason})')

    def _on_telemetry(self, sample: TelemetrySample) -> None:
        self.pub_odom.publish(cv.odom_from_state(sample.state,
                                                 self.get_clock().now().nanoseconds))

    def _on_target(self, msg) -> None:
        s = self.link.latest
        if s is None:
            return
        try:
            tgt = cv.target_from_attitude_msg(msg, self.mass)
        except ValueError as exc:
            self.targets_rejected += 1
            self.get_logger().warning(f'attitude_target rejected: {exc}',
                                      throttle_duration_sec=2.0)
            return
        R = s.state.R
        f = thrust_magnitude(tgt.phi_c, R, 0.0, math.inf)
        now = time.monotonic()
        if self.mode == 'attitude':
            self.ctl.set_attitude(tgt.R_d, f, now)
        else:
            Q = tgt.R_d.T @ R
            omega = kinematic_rate_command(Q, np.asarray(tgt.Omega_d, dtype=float), self.gains)
            self.ctl.set_body_rates(omega, f, now)


def main(args=None):
    return run_node(MavlinkBridgeNode, args)


if __name__ == '__main__':
    main()
