"""Position / thrust-direction control node, eq. (17)–(21) and Ω_d, Ω̇_d.

Subscribes ``odom`` and ``reference``; when both are present for the same stamp it runs
``core.position_control.PositionController.update`` and publishes ``attitude_target``
(MultiDOFJointTrajectory: R_d, Ω_d, Ω̇_d, φ̄_c/m). Nothing is published without fresh
odometry and a reference for that very stamp, so stale inputs never produce commands.
"""
from __future__ import annotations

from nav_msgs.msg import Odometry
from trajectory_msgs.msg import MultiDOFJointTrajectory

from ..core.fast_control import FastPositionController as PositionController
from . import conversions as cv
from . import qos
from .node_base import QgcNode, StampCache, run_node


class PositionControlNode(QgcNode):
    def __init__(self, **kwargs):
        super().__init__('position_control', 'position_control', reads_clock=False, **kwargs)
        self._make_stage()
        self._cache = StampCache()
        self._odom = {}   # stamp_ns -> state (only the newest few kept)
        self._ref = {}    # stamp_ns -> FlatOutput
        self._last_wall: float | None = None
        self.pub = self.create_publisher(MultiDOFJointTrajectory, 'attitude_target', qos.STATE)
        self.create_subscription(Odometry, 'odom', self._on_odom, qos.STATE)
        self.create_subscription(MultiDOFJointTrajectory, 'reference', self._on_ref, qos.STATE)
        self.start_watchdog(1.0, lambda: self._last_wall, 'odom')

    def _make_stage(self):
        sc = self.scenario
        self.stage = PositionController(sc.vehicle.mass, sc.vehicle.g, sc.position, sc.sim.h)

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

    def _on_ref(self, msg) -> None:
        try:
            ref = cv.flat_from_reference(msg)
        except cv.MessageError as exc:
            self.get_logger().error(f'reference ignored: {exc}', throttle_duration_sec=1.0)
            return
        t_ns = cv.stamp_ns(msg.header.stamp)
        self._ref = {t_ns: ref}
        self._try(t_ns)

    def _try(self, t_ns: int) -> None:
        if t_ns not in self._odom or t_ns not in self._ref:
            return
        out = self._cache.hit(t_ns)
        if out is None:
            ref = self._ref[t_ns]
            target = self.stage.update(self._odom[t_ns], ref)
            out = cv.attitude_target_msg(target, ref.b, self.scenario.vehicle.mass, t_ns)
            self._cache.store(t_ns, out)
        self.pub.publish(out)


def main(args=None):
    return run_node(PositionControlNode, args)


if __name__ == '__main__':
    main()
