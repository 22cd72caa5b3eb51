"""Guidance node: waypoints / analytic plan → ``reference`` at every odometry stamp.

Subscribes ``odom`` and ``waypoints`` (latched Path; ``offboard_state`` for a takeoff);
publishes ``reference``, ``planned_path`` and ``waypoint_markers``, all in ``world_frame``.
The reference for t_k answers odom t_k; the README (Nodes; Topics and frames: Waypoints)
says how a plan starts and how a Path is held, planned or rejected. The plan and its
orchestration are core/guidance_run's ``GuidanceRun``; this module is its topics. A Path's
CDR is decoded, converted and planned on the Replanner's worker, off the odometry callback.
"""
from __future__ import annotations

import functools
import sys

from rclpy.serialization import serialize_message

from ..core.guidance_run import REJECTED, GuidanceRun, plan_preview
from .params import QgcNode
from .runtime import run_node, wall_now
from .stamp_join import ODOM_TIMEOUT_S, InputWatch, StampCache, start_watchdog, take
from .wire import cdr
from .wire import conversions as cv
from .wire import topics as T


class GuidanceNode(QgcNode):
    # applied at run time (on_scenario_changed); the plan itself (trajectory.*, takeoff.*)
    # is read at start: a new plan comes as a Path on ``waypoints``
    LIVE = frozenset({'v_max', 'a_max', 'default_yaw', 'trajectory.order',
                      'planning.max_poses', 'planning.merge_distance', 'planning.max_distance',
                      'planning.lead_s', 'planning.timeout_s', 'geofence.enabled',
                      'geofence.max_horizontal', 'geofence.altitude_min',
                      'geofence.altitude_max'})

    def __init__(self, **kwargs):
        super().__init__('guidance', wall_clock=True, **kwargs)
        self.run = GuidanceRun(self.scenario, prepare=lambda plan, _pts: self._plan_messages(
            plan.trajectory, plan.trajectory.t_start, plan.waypoints))
        self._cache = StampCache()
        self.pub_ref = T.publisher(self, T.REFERENCE)
        self.pub_path = T.publisher(self, T.PLANNED_PATH)
        self.pub_markers = T.publisher(self, T.WAYPOINT_MARKERS)
        self._decode_odom = T.ODOM.decode
        T.subscription(self, T.ODOM, self._on_odom, raw=True)  # CDR in and out: wire/cdr.py
        T.subscription(self, T.WAYPOINTS, self._on_waypoints, raw=True)  # decoded on the worker
        # the plan is open loop (only the stamp counts), except during a takeoff
        self._odom_state = (functools.partial(cv.state_from_odom, frame_id=self.world_frame)
                            if self.run.takeoff_mode else (lambda m: None))
        if self.run.takeoff_mode:
            T.subscription(self, T.OFFBOARD_STATE, self._on_offboard_state)
        self.watch_odom = InputWatch(self, T.ODOM.name, 2.0 * ODOM_TIMEOUT_S,
                                     'publishing no reference until it returns')
        start_watchdog(self, (self.watch_odom,))
        self._publish_plan(self._plan_messages(self.guidance.trajectory, 0.0))
        self.get_logger().info(f'guidance ready: plan {self.scenario.trajectory["type"]}')

    @property
    def guidance(self):
        """The core Guidance flying (core.guidance)."""
        return self.run.guidance

    @property
    def replanner(self):
        return self.run.replanner

    def on_scenario_changed(self) -> None:
        self.run.configure(self.scenario)

    def destroy_node(self):
        self.run.close()
        return super().destroy_node()

    def _say(self, lines) -> None:
        # one call site per severity: rclpy refuses two severities from one line
        log = self.get_logger()
        for level, text in lines:
            if level == 'error':
                log.error(text)
            elif level == 'warning':
                log.warning(text)
            else:
                log.info(text)

    def _on_offboard_state(self, msg) -> None:
        active = msg.data == 'active'
        if active != self.run.vehicle_active:
            self.get_logger().info(f'vehicle {"follows" if active else "does not follow"} '
                                   f'our setpoints (bridge: {msg.data})')
        self.run.vehicle_active = active

    def _on_odom(self, raw: bytes) -> None:
        got = take(self, raw, self._decode_odom, self._odom_state, T.ODOM.name)
        if got is None:
            return
        t_ns, state = got
        self.watch_odom.seen(wall_now())
        lines, t0 = self.run.odometry(t_ns, state)
        self._say(lines)
        if t0 is not None:
            self._publish_plan(self._plan_messages(self.guidance.trajectory, t0))
        cached, events = self._cache.hit(t_ns), ()
        if cached is None:
            ref, events = self.run.reference(t_ns)   # a new plan may take over
            cached = cdr.reference(ref, t_ns, self.world_frame)
            self._cache.store(t_ns, cached)
        self.pub_ref.publish(cached)
        for event in events:                                  # after the reference is out
            lines, payload = self.run.describe(event)
            self._say(lines)
            if payload is not None:
                self._publish_plan(payload)
        held = self.run.take_pending()
        if held is not None:
            self._on_waypoints(held)

    def _on_waypoints(self, raw) -> None:
        """A Path as CDR bytes (or a Path message): its pose count read at once, the rest
        decoded, converted and planned on the replanner's worker."""
        if not isinstance(raw, (bytes, bytearray, memoryview)):
            raw = serialize_message(raw)
        try:
            n = cdr.path_pose_count(raw)
        except cv.MessageError as exc:
            self.get_logger().error(f'{REJECTED}{exc}')
            return
        wf = self.world_frame
        self._say(self.run.path(raw, n, lambda: cv.waypoints_from_path(cdr.path(raw), wf)))

    def _plan_messages(self, traj, t0: float, waypoints=()):
        """(planned_path, waypoint_markers) of a plan from t0 on."""
        wf = self.world_frame
        return (cv.path_msg(plan_preview(traj, t0), stamp_ns_=self.run.last_t_ns or 0,
                            frame_id=wf), cv.waypoint_markers(waypoints, wf))

    def _publish_plan(self, messages) -> None:
        path, markers = messages
        self.pub_path.publish(path)
        self.pub_markers.publish(markers)


def main(args=None):
    return run_node(GuidanceNode, args)


if __name__ == '__main__':
    sys.exit(main())
