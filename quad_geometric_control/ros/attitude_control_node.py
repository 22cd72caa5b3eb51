"""Finite-time attitude control node, eq. (27)–(34), and the thrust of eq. (18).

Subscribes ``odom`` and ``attitude_target``; for matching stamps publishes ``wrench_cmd``
(geometry_msgs/WrenchStamped in base_link, FLU): force.z = f = e3ᵀRᵀφ̄_c (clamped),
torque = τ of eq. (32).
"""
from __future__ import annotations

from geometry_msgs.msg import WrenchStamped
from nav_msgs.msg import Odometry
from trajectory_msgs.msg import MultiDOFJointTrajectory

from ..core.fast_control import FastFiniteTimeAttitudeController as FiniteTimeAttitudeController
from ..core.position_control import thrust_magnitude
from . import conversions as cv
from . import qos
from .node_base import QgcNode, StampCache, run_node


class AttitudeControlNode(QgcNode):
    def __init__(self, **kwargs):
        super().__init__('attitude_control', 'attitude_control', reads_clock=False, **kwargs)
        self._make_stage()
        self._cache = StampCache()
        self._odom = {}
        self._target = {}
        self._last_wall: float | None = None
        self.pub = self.create_publisher(WrenchStamped, 'wrench_cmd', qos.STATE)
        self.create_subscription(Odometry, 'odom', self._on_odom, qos.STATE)
        self.create_subscription(MultiDOFJointTrajectory, 'attitude_target', self._on_target,
                                 qos.STATE)
        self.start_watchdog(1.0, lambda: self._last_wall, 'odom')

    def _make_stage(self):
        sc = self.scenario
        self.stage = FiniteTimeAttitudeController(sc.vehicle.J, sc.attitude)
        self.f_min, self.f_max = sc.position.f_min, sc.position.f_max

    def on_scenario_changed(self) -> None:
        self._make_stage()

    def _on_odom(self, msg: Odometry) -> None:
        try:
            state = cv.state_from_odom(msg)
        except cv.MessageError as exc:
            self.get_logger().error(f'odom ignored: {exc}', throttle_duration_sec=1.0)
            return
        self._last_wall = self.wall_now()
        t_ns = cv.stamp_ns(msg.header.stamp)
        self._odom = {t_ns: state}
        self._try(t_ns)

    def _on_target(self, msg) -> None:
        try:
            target = cv.target_from_attitude_msg(msg, self.scenario.vehicle.mass)
        except cv.MessageError as exc:
            self.get_logger().error(f'attitude_target ignored: {exc}', throttle_duration_sec=1.0)
            return
        t_ns = cv.stamp_ns(msg.header.stamp)
        self._target = {t_ns: target}
        self._try(t_ns)

    def _try(self, t_ns: int) -> None:
        if t_ns not in self._odom or t_ns not in self._target:
            return
        out = self._cache.hit(t_ns)
        if out is None:
            state, target = self._odom[t_ns], self._target[t_ns]
            f = thrust_magnitude(target.phi_c, state.R, self.f_min, self.f_max)
            tau = self.stage.update(state, target)
            out = cv.wrench_msg(f, tau, t_ns)
            self._cache.store(t_ns, out)
        self.pub.publish(out)


def main(args=None):
    return run_node(AttitudeControlNode, args)


if __name__ == '__main__':
    main()
