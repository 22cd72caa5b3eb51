"""Guidance node: waypoints / analytic plan → ``reference`` at every odometry stamp.

Subscribes ``odom`` (nav_msgs/Odometry) and ``waypoints`` (nav_msgs/Path, latched).
Publishes ``reference`` (MultiDOFJointTrajectory; see ros/conversions.py), ``planned_path``
(nav_msgs/Path, the plan sampled for RViz/Foxglove) and ``waypoint_markers``
(visualization_msgs/MarkerArray). The reference for stamp t_k is published when odom t_k
arrives, so in lockstep every stage works on the same instant.

Guidance's only time is the odometry stamp (it never reads ``/clock``: one callback per
step less, docs/performance.md): a Path that arrives before the first odometry is held
and planned from the first odometry's time; ``planned_path`` carries the newest
odometry stamp. With ``trajectory.start: first_odometry`` (``qgc-bringup --plant
mavlink`` sets it) an analytic plan (helix, circle, lemniscate, hover) starts at the first
odometry's time — t_start (and a finite t_end) shifted by it — so that on the wall clock
of a real vehicle (epoch seconds) the helix starts where it does at t = 0 in simulation,
not ~1.7e9 s into it. The default ``zero`` keeps t = 0 of the graph's clock as the origin
(a guidance node restarted mid-flight continues the same plan).

Paths are planned off the odometry callback, on core.guidance.Replanner's worker thread
(issue 13: a large Path planned in the callback stalled the chain): converting the Path,
planning it and building ``planned_path`` and the markers all happen there, while the
current plan keeps answering odometry. The new plan takes over at its switch time, from
the reference state there; what happened to each Path (in force, rejected and why,
superseded) is logged from the odometry callback. A Path with more than
``planning.max_poses`` poses is rejected at once.
"""
from __future__ import annotations

import numpy as np
from nav_msgs.msg import Odometry, Path
from rclpy.serialization import serialize_message
from std_msgs.msg import String
from visualization_msgs.msg import Marker, MarkerArray

from ..core.guidance import Guidance, Replanner, vehicle_accel_limit
from ..core.params import geofence_from
from ..core.takeoff import TakeoffJoin
from ..core.trajectory import ANALYTIC_TYPES, trajectory_from_config
from . import cdr
from . import conversions as cv
from . import qos
from .node_base import QgcNode, StampCache, run_node

PLANNED_PATH_SAMPLES = 200
ANALYTIC_PREVIEW_S = 10.0  # how much of an endless analytic plan planned_path shows


class GuidanceNode(QgcNode):
    def __init__(self, **kwargs):
        super().__init__('guidance', 'guidance', reads_clock=False, **kwargs)
        self.guidance = self._make_guidance()
        gd = self.scenario.guidance
        self.replanner = Replanner(self.guidance, gd['planning.lead_s'], gd['planning.timeout_s'],
                                   prepare=self._prepare_plan)
        self._cache = StampCache()
        self._last_odom_ns: int | None = None
        self._last_odom_wall: float | None = None
        self._pending_path: bytes | None = None  # waypoints that came before any odom
        self.pub_ref = self.create_publisher(cv.MultiDOFJointTrajectory, 'reference', qos.STATE)
        self.pub_path = self.create_publisher(Path, 'planned_path', qos.LATCHED)
        self.pub_markers = self.create_publisher(MarkerArray, 'waypoint_markers', qos.LATCHED)
        self.create_subscription(Odometry, 'odom', self._on_odom, qos.STATE,
                                 raw=True)   # CDR in and out: ros/cdr.py
        self.create_subscription(Path, 'waypoints', self._on_waypoints, qos.LATCHED,
                                 raw=True)   # decoded on the planning worker (cdr.path)
        # trajectory.start takeoff: the bridge's state ('active' = the vehicle follows us)
        self.takeoff: TakeoffJoin | None = None
        self._vehicle_active = False
        self._events_logged = 0
        self._shift_logged = False
        if self.scenario.guidance['trajectory.start'] == 'takeoff':
            self.create_subscription(String, 'offboard_state', self._on_offboard_state,
                                     qos.LATCHED)
        self.start_watchdog(2.0, lambda: self._last_odom_wall, 'odom')
        self._publish_plan(t0=0.0)
        self.get_logger().info(f'guidance ready: plan {self.scenario.trajectory["type"]}')

    def _make_guidance(self, t0: float = 0.0) -> Guidance:
        gd = self.scenario.guidance
        cfg = dict(self.scenario.trajectory)
        if t0 != 0.0 and cfg['type'] in ANALYTIC_TYPES:
            cfg['t_start'] = float(cfg.get('t_start', 0.0)) + t0
            if 't_end' in cfg:
                cfg['t_end'] = float(cfg['t_end']) + t0
        traj = trajectory_from_config(cfg)
        sc = self.scenario
        a_vehicle = vehicle_accel_limit(sc.position.f_max, sc.vehicle.mass, sc.vehicle.g)
        return Guidance(traj, gd['v_max'], gd['a_max'], gd['default_yaw'],
                        gd['trajectory.order'], a_vehicle=a_vehicle,
                        merge_m=gd['planning.merge_distance'],
                        max_distance_m=gd['planning.max_distance'],
                        max_poses=int(gd['planning.max_poses']), geofence=geofence_from(gd))

    def on_scenario_changed(self) -> None:
        gd, g = self.scenario.guidance, self.guidance
        g.v_max, g.a_max = gd['v_max'], gd['a_max']
        g.merge_m, g.max_distance_m = gd['planning.merge_distance'], gd['planning.max_distance']
        g.max_poses, g.geofence = int(gd['planning.max_poses']), geofence_from(gd)
        self.replanner.lead_s, self.replanner.timeout_s = (gd['planning.lead_s'],
                                                           gd['planning.timeout_s'])

    def destroy_node(self):
        self.replanner.close()
        return super().destroy_node()

    # -- callbacks ----------------------------------------------------------------------
    def _on_offboard_state(self, msg: String) -> None:
        active = msg.data == 'active'
        if active != self._vehicle_active:
            self.get_logger().info(f'vehicle {"follows" if active else "does not follow"} '
                                   f'our setpoints (bridge: {msg.data})')
        self._vehicle_active = active

    def _start_takeoff(self) -> None:
        sc = self.scenario
        gd = sc.guidance
        self.takeoff = TakeoffJoin(trajectory_from_config(dict(sc.trajectory)), gd['v_max'],
                                   self.guidance.a_limit, min_height=gd['takeoff.min_height'],
                                   horizon_s=gd['takeoff.horizon_s'], join_s=gd['takeoff.join_s'])
        self.guidance.trajectory = self.takeoff

    def _on_odom(self, raw: bytes) -> None:
        # the plan is open loop (only the stamp counts), except for the takeoff
        convert = (lambda m: None) if self.takeoff is None and \
            self.scenario.guidance['trajectory.start'] != 'takeoff' else cv.state_from_odom
        got = self.take(raw, cdr.odometry, convert, 'odom')
        if got is None:
            return
        t_ns = got[0]
        if self.scenario.guidance['trajectory.start'] == 'takeoff' and got[1] is not None:
            if self.takeoff is None and self.guidance.plans == 1:
                self._start_takeoff()
            if self.guidance.trajectory is self.takeoff:
                self.takeoff.update(cv.ns_to_s(t_ns), got[1].b, got[1].v, self._vehicle_active)
                if self.takeoff.shift_reason and not self._shift_logged:
                    self.get_logger().warning(f'takeoff: {self.takeoff.shift_reason}')
                    self._shift_logged = True
                for _, what in self.takeoff.events[self._events_logged:]:
                    self.get_logger().info(f'takeoff: {what}')
                self._events_logged = len(self.takeoff.events)
        self._last_odom_wall = self.wall_now()
        cached = self._cache.hit(t_ns)
        if self._last_odom_ns is None and self.guidance.plans == 1 \
                and self.scenario.guidance['trajectory.start'] == 'first_odometry' \
                and self.scenario.trajectory['type'] in ANALYTIC_TYPES:
            t0 = cv.ns_to_s(t_ns)
            self.guidance = self._make_guidance(t0)
            self.replanner.guidance = self.guidance
            self.get_logger().info(f'{self.scenario.trajectory["type"]} plan starts at the '
                                   f'first odometry, t = {t0:.3f} s')
            self._publish_plan(t0=t0)
        events = ()
        if cached is None:
            self._last_odom_ns = t_ns
            events = self.replanner.step(cv.ns_to_s(t_ns))   # a new plan may take over
            ref = self.guidance.sample(cv.ns_to_s(t_ns))
            cached = cdr.reference(ref, t_ns)
            self._cache.store(t_ns, cached)
        self.pub_ref.publish(cached)
        for event in events:                                  # after the reference is out
            self._log_event(event)
        if self._pending_path is not None and not self._taking_off():
            msg, self._pending_path = self._pending_path, None
            self._on_waypoints(msg)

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
        rid, t_switch = self.replanner.submit(lambda: cv.waypoints_from_path(cdr.path(raw)),
                                              cv.ns_to_s(self._last_odom_ns), n)
        self.get_logger().info(f'waypoints #{rid} ({n} poses): planning, to take over at '
                               f't = {t_switch:.3f} s')

    def _log_event(self, event) -> None:
        log = self.get_logger()
        if event.kind == 'rejected':
            log.error(f'waypoints rejected, current plan keeps flying: {event.message}')
            return
        if event.kind == 'retrying':
            log.warning(f'waypoints #{event.request} {event.message}')
            return
        if event.kind == 'superseded':
            log.info(f'waypoints #{event.request} {event.message}')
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

    def _prepare_plan(self, plan, points_ned):
        """On the replanner's worker: the plan's planned_path and markers."""
        return self._plan_messages(plan.trajectory, plan.trajectory.t_start, plan.waypoints)

    # -- visualisation ------------------------------------------------------------------
    def _publish_plan(self, t0: float, waypoints=None) -> None:
        path, markers = self._plan_messages(self.guidance.trajectory, t0, waypoints)
        self.pub_path.publish(path)
        self.pub_markers.publish(markers)

    def _plan_messages(self, traj, t0: float, waypoints=None):
        """(planned_path, waypoint_markers) of a plan from t0 on."""
        t_end = traj.t_end if np.isfinite(traj.t_end) else t0 + ANALYTIC_PREVIEW_S
        ts = np.linspace(max(t0, traj.t_start), t_end, PLANNED_PATH_SAMPLES)
        s = traj.sample_many(ts)
        stamp = self._last_odom_ns or 0
        path = cv.path_msg(s['b'], stamp_ns_=stamp)
        markers = MarkerArray()
        for i, p in enumerate([] if waypoints is None else waypoints):
            m = Marker()
            m.header.frame_id = cv.WORLD_FRAME
            m.ns, m.id, m.type, m.action = 'waypoints', i, Marker.SPHERE, Marker.ADD
            e = cv.frames.enu_from_ned(p)
            m.pose.position.x, m.pose.position.y, m.pose.position.z = map(float, e)
            m.pose.orientation.w = 1.0
            m.scale.x = m.scale.y = m.scale.z = 0.1
            m.color.g, m.color.a = 1.0, 1.0
            markers.markers.append(m)
        return path, markers


def main(args=None):
    return run_node(GuidanceNode, args)


if __name__ == '__main__':
    main()
