"""Guidance node: waypoints / analytic plan → ``reference`` at every odometry stamp.

Subscribes ``odom`` (nav_msgs/Odometry) and ``waypoints`` (nav_msgs/Path, latched).
Publishes ``reference`` (MultiDOFJointTrajectory; see wire/conversions.py), ``planned_path``
(nav_msgs/Path, the plan sampled for RViz/Foxglove) and ``waypoint_markers``
(visualization_msgs/MarkerArray). All of them are in ``world_frame`` (map or odom): a
Path or odometry in another frame is rejected with the reason. The reference for stamp
t_k is published when odom t_k arrives, so in lockstep every stage works on the same
instant.

Guidance's only time is the odometry stamp (it never reads ``/clock``: one callback per
step less, docs/performance.md): a Path that arrives before the first odometry is held
and planned from the first odometry's time; ``planned_path`` carries the newest
odometry stamp. ``trajectory.start``: ``zero`` keeps t = 0 of the graph's clock as the
origin (a guidance node restarted mid-flight continues the same plan);
``first_odometry`` starts an analytic plan (helix, circle, lemniscate, hover) at the
first odometry's time, so that on the wall clock of a real vehicle (epoch seconds) the
helix starts where it does at t = 0 in simulation; ``takeoff`` (``qgc-bringup --plant
mavlink``) flies core/takeoff.py's climb and join once the bridge's ``offboard_state``
says ``active``, and holds Paths until the takeoff is done.

Paths are planned off the odometry callback, on core.guidance.Replanner's worker thread:
the Path's CDR is decoded (wire/cdr.path), converted and planned there, and its
``planned_path`` and markers built, while the current plan keeps answering odometry. The
new plan takes over at its switch time; what happened to each Path (in force, rejected
and why, superseded) is logged from the odometry callback. A Path with more than
``planning.max_poses`` poses is rejected at once, before decoding.
"""
from __future__ import annotations

import functools
import sys

import numpy as np
from rclpy.serialization import serialize_message

from ..core.guidance import Guidance, Replanner, vehicle_accel_limit
from ..core.params import geofence_from
from ..core.takeoff import TakeoffJoin
from ..core.trajectory import ANALYTIC_TYPES, trajectory_from_config
from .params import QgcNode
from .runtime import run_node, wall_now
from .stamp_join import ODOM_TIMEOUT_S, InputWatch, StampCache, start_watchdog, take
from .wire import cdr
from .wire import conversions as cv
from .wire import topics as T

PLANNED_PATH_SAMPLES = 200
ANALYTIC_PREVIEW_S = 10.0  # how much of an endless analytic plan planned_path shows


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
        self.guidance = self._make_guidance()
        gd = self.scenario.guidance
        self.replanner = Replanner(self.guidance, gd['planning.lead_s'], gd['planning.timeout_s'],
                                   prepare=lambda plan, _pts: self._plan_messages(
                                       plan.trajectory, plan.trajectory.t_start, plan.waypoints))
        self._cache = StampCache()
        self._last_odom_ns: int | None = None
        self._pending_path: bytes | None = None   # waypoints that came before any odom
        self.pub_ref = T.publisher(self, T.REFERENCE)
        self.pub_path = T.publisher(self, T.PLANNED_PATH)
        self.pub_markers = T.publisher(self, T.WAYPOINT_MARKERS)
        self._decode_odom = T.ODOM.decode
        T.subscription(self, T.ODOM, self._on_odom, raw=True)  # CDR in and out: wire/cdr.py
        T.subscription(self, T.WAYPOINTS, self._on_waypoints, raw=True)  # decoded on the worker
        self._takeoff_mode = gd['trajectory.start'] == 'takeoff'
        wf = self.world_frame
        self._odom_state = functools.partial(cv.state_from_odom, frame_id=wf)
        self.takeoff: TakeoffJoin | None = None
        self._vehicle_active = False    # the bridge's offboard_state: the vehicle follows us
        self._events_logged = 0
        if self._takeoff_mode:
            T.subscription(self, T.OFFBOARD_STATE, self._on_offboard_state)
        self.watch_odom = InputWatch(self, T.ODOM.name, 2.0 * ODOM_TIMEOUT_S,
                                     'publishing no reference until it returns')
        start_watchdog(self, (self.watch_odom,))
        self._publish_plan(t0=0.0)
        self.get_logger().info(f'guidance ready: plan {self.scenario.trajectory["type"]}')

    def _make_guidance(self, t0: float = 0.0) -> Guidance:
        gd = self.scenario.guidance
        cfg = dict(self.scenario.trajectory)
        if t0 != 0.0 and cfg['type'] in ANALYTIC_TYPES:
            cfg['t_start'] = float(cfg.get('t_start', 0.0)) + t0
            if 't_end' in cfg:
                cfg['t_end'] = float(cfg['t_end']) + t0
        sc = self.scenario
        a_vehicle = vehicle_accel_limit(sc.position.f_max, sc.vehicle.mass, sc.vehicle.g)
        g = Guidance(trajectory_from_config(cfg), gd['v_max'], gd['a_max'], gd['default_yaw'],
                     gd['trajectory.order'], a_vehicle=a_vehicle)
        self._set_limits(g)
        return g

    def _set_limits(self, g: Guidance) -> None:
        gd = self.scenario.guidance
        g.v_max, g.a_max, g.default_yaw = gd['v_max'], gd['a_max'], gd['default_yaw']
        g.order = gd['trajectory.order']
        g.merge_m, g.max_distance_m = gd['planning.merge_distance'], gd['planning.max_distance']
        g.max_poses, g.geofence = int(gd['planning.max_poses']), geofence_from(gd)

    def on_scenario_changed(self) -> None:
        gd = self.scenario.guidance
        self._set_limits(self.guidance)
        self.replanner.lead_s, self.replanner.timeout_s = (gd['planning.lead_s'],
                                                           gd['planning.timeout_s'])

    def destroy_node(self):
        self.replanner.close()
        return super().destroy_node()

    # -- callbacks ----------------------------------------------------------------------
    def _on_offboard_state(self, msg) -> None:
        active = msg.data == 'active'
        if active != self._vehicle_active:
            self.get_logger().info(f'vehicle {"follows" if active else "does not follow"} '
                                   f'our setpoints (bridge: {msg.data})')
        self._vehicle_active = active

    def _on_odom(self, raw: bytes) -> None:
        # the plan is open loop (only the stamp counts), except during a takeoff
        got = take(self, raw, self._decode_odom,
                   self._odom_state if self._takeoff_mode else (lambda m: None), T.ODOM.name)
        if got is None:
            return
        t_ns, state = got
        self.watch_odom.seen(wall_now())
        if self._takeoff_mode and state is not None:
            self._fly_takeoff(cv.ns_to_s(t_ns), state)
        if self._last_odom_ns is None and self.guidance.plans == 1 \
                and self.scenario.guidance['trajectory.start'] == 'first_odometry' \
                and self.scenario.trajectory['type'] in ANALYTIC_TYPES:
            t0 = cv.ns_to_s(t_ns)
            self.guidance = self.replanner.guidance = self._make_guidance(t0)
            self.get_logger().info(f'{self.scenario.trajectory["type"]} plan starts at the '
                                   f'first odometry, t = {t0:.3f} s')
            self._publish_plan(t0=t0)
        cached, events = self._cache.hit(t_ns), ()
        if cached is None:
            self._last_odom_ns = t_ns
            events = self.replanner.step(cv.ns_to_s(t_ns))   # a new plan may take over
            cached = cdr.reference(self.guidance.sample(cv.ns_to_s(t_ns)), t_ns,
                                   self.world_frame)
            self._cache.store(t_ns, cached)
        self.pub_ref.publish(cached)
        for event in events:                                  # after the reference is out
            self._log_event(event)
        if self._pending_path is not None and not self._taking_off():
            raw_path, self._pending_path = self._pending_path, None
            self._on_waypoints(raw_path)

    def _fly_takeoff(self, t: float, state) -> None:
        """trajectory.start takeoff: start it at the first odometry, feed it the vehicle's
        state, log what it did (core/takeoff.py decides)."""
        if self.takeoff is None and self.guidance.plans == 1:
            sc, gd = self.scenario, self.scenario.guidance
            self.takeoff = TakeoffJoin(trajectory_from_config(dict(sc.trajectory)), gd['v_max'],
                                       self.guidance.a_limit, min_height=gd['takeoff.min_height'],
                                       horizon_s=gd['takeoff.horizon_s'],
                                       join_s=gd['takeoff.join_s'],
                                       climb_v_max=gd['takeoff.climb_speed'] or None,
                                       climb_a_max=gd['takeoff.climb_accel'] or None)
            self.guidance.trajectory = self.takeoff
            self.takeoff.update(t, state.b, state.v, self._vehicle_active)   # places it
            if self.takeoff.shift_reason:
                self.get_logger().warning(f'takeoff: {self.takeoff.shift_reason}')
        elif self.takeoff is not None and self.guidance.trajectory is self.takeoff:
            self.takeoff.update(t, state.b, state.v, self._vehicle_active)
        if self.takeoff is not None:
            for _, what in self.takeoff.events[self._events_logged:]:
                self.get_logger().info(f'takeoff: {what}')
            self._events_logged = len(self.takeoff.events)

    def _taking_off(self) -> bool:
        return (self.takeoff is not None and self.guidance.trajectory is self.takeoff
                and self.takeoff.phase != 'plan')

    def _on_waypoints(self, raw) -> None:
        """A Path as CDR bytes (or a Path message): its pose count read at once, the rest
        decoded, converted and planned on the replanner's worker."""
        if not isinstance(raw, (bytes, bytearray, memoryview)):
            raw = serialize_message(raw)
        try:
            n = cdr.path_pose_count(raw)
        except cv.MessageError as exc:
            self.get_logger().error(f'waypoints rejected, current plan keeps flying: {exc}')
            return
        if self._last_odom_ns is None or self._taking_off():
            self._pending_path = raw
            self.get_logger().info(f'waypoints ({n} poses) held until the '
                                   + ('first odometry gives the time to plan from'
                                      if self._last_odom_ns is None else 'takeoff is done'))
            return
        if n > self.guidance.max_poses:
            self.get_logger().error(
                f'waypoints rejected, current plan keeps flying: waypoints: {n} poses, more '
                f'than planning.max_poses = {self.guidance.max_poses}; split the Path')
            return
        wf = self.world_frame
        rid, t_switch = self.replanner.submit(lambda: cv.waypoints_from_path(cdr.path(raw), wf),
                                              cv.ns_to_s(self._last_odom_ns), n)
        self.get_logger().info(f'waypoints #{rid} ({n} poses): planning, to take over at '
                               f't = {t_switch:.3f} s')

    def _log_event(self, event) -> None:
        log = self.get_logger()
        if event.kind == 'rejected':
            log.error(f'waypoints rejected, current plan keeps flying: {event.message}')
            return
        if event.kind in ('retrying', 'superseded'):
            (log.warning if event.kind == 'retrying' else log.info)(
                f'waypoints #{event.request} {event.message}')
            return
        traj = event.plan.trajectory
        log.info(f'new plan #{self.guidance.plans}: {len(event.plan.waypoints)} waypoints, '
                 f't = {traj.t_start:.2f} .. {traj.t_end:.2f} s'
                 + ('' if event.plan.timed else ' (times allocated)')
                 + f', planned in {event.planning_s:.3f} s')
        for note in event.plan.notes:
            log.warning(f'plan adjusted: {note}')
        if self.guidance.retime_reason:
            log.warning(f'plan re-timed: {self.guidance.retime_reason}')
        path, markers = event.payload
        self.pub_path.publish(path)
        self.pub_markers.publish(markers)

    # -- visualisation ------------------------------------------------------------------
    def _publish_plan(self, t0: float) -> None:
        path, markers = self._plan_messages(self.guidance.trajectory, t0)
        self.pub_path.publish(path)
        self.pub_markers.publish(markers)

    def _plan_messages(self, traj, t0: float, waypoints=()):
        """(planned_path, waypoint_markers) of a plan from t0 on."""
        t_end = traj.t_end if np.isfinite(traj.t_end) else t0 + ANALYTIC_PREVIEW_S
        s = traj.sample_many(np.linspace(max(t0, traj.t_start), t_end, PLANNED_PATH_SAMPLES))
        wf = self.world_frame
        return (cv.path_msg(s['b'], stamp_ns_=self._last_odom_ns or 0, frame_id=wf),
                cv.waypoint_markers(waypoints, wf))


def main(args=None):
    return run_node(GuidanceNode, args)


if __name__ == '__main__':
    sys.exit(main())
