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
"""
from __future__ import annotations

import sys

import numpy as np
from nav_msgs.msg import Path
from visualization_msgs.msg import Marker, MarkerArray

from ..core.guidance import Guidance, PlanRejected, hover_plan, vehicle_accel_limit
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
    # applied at run time (on_scenario_changed); the plan itself (trajectory.*) is read at
    # start: a new plan comes as a Path on ``waypoints``
    LIVE = frozenset({'v_max', 'a_max', 'default_yaw', 'trajectory.order'})

    def __init__(self, **kwargs):
        super().__init__('guidance', wall_clock=True, **kwargs)
        self.guidance = self._make_guidance()
        self._cache = StampCache()
        self._last_odom_ns: int | None = None
        self._pending_path: Path | None = None   # waypoints that came before any odom
        self.pub_ref = T.publisher(self, T.REFERENCE)
        self.pub_path = T.publisher(self, T.PLANNED_PATH)
        self.pub_markers = T.publisher(self, T.WAYPOINT_MARKERS)
        self._decode_odom = T.ODOM.decode
        T.subscription(self, T.ODOM, self._on_odom, raw=True)  # CDR in and out: wire/cdr.py
        T.subscription(self, T.WAYPOINTS, self._on_waypoints)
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
        traj = trajectory_from_config(cfg)
        sc = self.scenario
        a_vehicle = vehicle_accel_limit(sc.position.f_max, sc.vehicle.mass, sc.vehicle.g)
        return Guidance(traj, gd['v_max'], gd['a_max'], gd['default_yaw'],
                        gd['trajectory.order'], a_vehicle=a_vehicle)

    def on_scenario_changed(self) -> None:
        gd, g = self.scenario.guidance, self.guidance
        g.v_max, g.a_max, g.default_yaw = gd['v_max'], gd['a_max'], gd['default_yaw']
        g.order = gd['trajectory.order']

    # -- callbacks ----------------------------------------------------------------------
    def _on_odom(self, raw: bytes) -> None:
        got = take(self, raw, self._decode_odom, lambda m: None,   # the plan is open loop:
                   T.ODOM.name)                                     # only the stamp counts
        if got is None:
            return
        t_ns = got[0]
        self.watch_odom.seen(wall_now())
        cached = self._cache.hit(t_ns)
        if self._last_odom_ns is None and self.guidance.plans == 1 \
                and self.scenario.guidance['trajectory.start'] == 'first_odometry' \
                and self.scenario.trajectory['type'] in ANALYTIC_TYPES:
            t0 = cv.ns_to_s(t_ns)
            self.guidance = self._make_guidance(t0)
            self.get_logger().info(f'{self.scenario.trajectory["type"]} plan starts at the '
                                   f'first odometry, t = {t0:.3f} s')
            self._publish_plan(t0=t0)
        if cached is None:
            self._last_odom_ns = t_ns
            ref = self.guidance.sample(cv.ns_to_s(t_ns))
            cached = cdr.reference(ref, t_ns)
            self._cache.store(t_ns, cached)
        self.pub_ref.publish(cached)
        if self._pending_path is not None:
            msg, self._pending_path = self._pending_path, None
            self._on_waypoints(msg)

    def _on_waypoints(self, msg: Path) -> None:
        if self._last_odom_ns is None:
            self._pending_path = msg
            self.get_logger().info(f'waypoints ({len(msg.poses)} poses) held until the '
                                   'first odometry gives the time to plan from')
            return
        t_now = cv.ns_to_s(self._last_odom_ns)
        try:
            pts, times, yaws = cv.waypoints_from_path(msg)
            traj = self.guidance.replan(pts, times, yaws, t_now)
        except (cv.MessageError, PlanRejected) as exc:
            self.get_logger().error(f'waypoints rejected, current plan keeps flying: {exc}')
            return
        self.get_logger().info(
            f'new plan #{self.guidance.plans}: {len(pts)} waypoints, t = {traj.t_start:.2f} .. '
            f'{traj.t_end:.2f} s' + (' (times allocated)' if times is None else ''))
        if self.guidance.retime_reason:
            self.get_logger().warning(f'plan re-timed: {self.guidance.retime_reason}')
        self._publish_plan(t0=t_now, waypoints=pts)

    # -- visualisation ------------------------------------------------------------------
    def _publish_plan(self, t0: float, waypoints=None) -> None:
        traj = self.guidance.trajectory
        t_end = traj.t_end if np.isfinite(traj.t_end) else t0 + ANALYTIC_PREVIEW_S
        ts = np.linspace(max(t0, traj.t_start), t_end, PLANNED_PATH_SAMPLES)
        s = traj.sample_many(ts)
        stamp = self._last_odom_ns or 0
        self.pub_path.publish(cv.path_msg(s['b'], stamp_ns_=stamp))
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
        self.pub_markers.publish(markers)


def main(args=None):
    return run_node(GuidanceNode, args)


if __name__ == '__main__':
    sys.exit(main())
