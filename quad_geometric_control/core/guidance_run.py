"""Guidance's run, ROS-free: the plan in force and how it starts (``trajectory.start``:
zero, first_odometry, takeoff), Paths held until there is a time to plan from, replans on
core.guidance's Replanner, and what to log of each.

``ros/guidance_node.py`` puts it behind topics (the README's Waypoints paragraph says what a
user sees). Its only time is the odometry stamp, ns; methods return the lines to log as
(level, text) pairs, level one of 'info', 'warning', 'error'.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from .guidance import Guidance, PlanEvent, Replanner, vehicle_accel_limit
from .params import Scenario, geofence_from
from .takeoff import TakeoffJoin
from .trajectory import ANALYTIC_TYPES, trajectory_from_config

PLANNED_PATH_SAMPLES = 200
ANALYTIC_PREVIEW_S = 10.0  # how much of an endless analytic plan a preview shows

Lines = list[tuple[str, str]]
REJECTED = 'waypoints rejected, current plan keeps flying: '


def guidance_from_scenario(sc: Scenario, t0: float = 0.0) -> Guidance:
    """The scenario's plan (``trajectory.*``), an analytic one started at ``t0`` s, with
    the guidance group's limits (:func:`set_limits`)."""
    gd, cfg = sc.guidance, dict(sc.trajectory)
    if t0 != 0.0 and cfg['type'] in ANALYTIC_TYPES:
        cfg['t_start'] = float(cfg.get('t_start', 0.0)) + t0
        if 't_end' in cfg:
            cfg['t_end'] = float(cfg['t_end']) + t0
    a_vehicle = vehicle_accel_limit(sc.position.f_max, sc.vehicle.mass, sc.vehicle.g)
    g = Guidance(trajectory_from_config(cfg), gd['v_max'], gd['a_max'], gd['default_yaw'],
                 gd['trajectory.order'], a_vehicle=a_vehicle)
    set_limits(g, gd)
    return g


def set_limits(g: Guidance, gd: dict) -> None:
    """The guidance group's run-time parameters onto ``g`` (for the next Path)."""
    g.v_max, g.a_max, g.default_yaw = gd['v_max'], gd['a_max'], gd['default_yaw']
    g.order = gd['trajectory.order']
    g.merge_m, g.max_distance_m = gd['planning.merge_distance'], gd['planning.max_distance']
    g.max_poses, g.geofence = int(gd['planning.max_poses']), geofence_from(gd)


def plan_preview(traj, t0: float) -> np.ndarray:
    """Positions (PLANNED_PATH_SAMPLES × 3, NED, m) of ``traj`` from ``t0`` s to its end,
    or ANALYTIC_PREVIEW_S of an endless one."""
    t_end = traj.t_end if np.isfinite(traj.t_end) else t0 + ANALYTIC_PREVIEW_S
    return traj.sample_many(np.linspace(max(t0, traj.t_start), t_end,
                                        PLANNED_PATH_SAMPLES))['b']


class GuidanceRun:
    """The plan of scenario ``sc`` answering odometry stamps. ``prepare`` goes to the
    Replanner (built on its worker after a plan: the caller's payload). ``configure(sc)``
    applies a changed scenario's run-time parameters."""

    def __init__(self, sc: Scenario, prepare: Callable | None = None):
        self.sc = sc
        gd = sc.guidance
        self.start = gd['trajectory.start']             # read once: not a run-time parameter
        self.guidance = guidance_from_scenario(sc)
        self.replanner = Replanner(self.guidance, gd['planning.lead_s'],
                                   gd['planning.timeout_s'], prepare=prepare)
        self.takeoff: TakeoffJoin | None = None
        self.vehicle_active = False     # the bridge's offboard_state: the vehicle follows us
        self.last_t_ns: int | None = None   # the newest stamp a reference was computed for
        self.pending = None             # a Path (opaque) held for a time to plan from
        self._events_logged = 0
        self._warnings_logged = 0

    @property
    def takeoff_mode(self) -> bool:
        return self.start == 'takeoff'

    @property
    def taking_off(self) -> bool:
        return (self.takeoff is not None and self.guidance.trajectory is self.takeoff
                and self.takeoff.phase != 'plan')

    def configure(self, sc: Scenario) -> None:
        self.sc, gd = sc, sc.guidance
        set_limits(self.guidance, gd)
        self.replanner.lead_s, self.replanner.timeout_s = (gd['planning.lead_s'],
                                                           gd['planning.timeout_s'])

    def close(self) -> None:
        self.replanner.close()

    def odometry(self, t_ns: int, state) -> tuple[Lines, float | None]:
        """Odometry stamped ``t_ns`` (``state``: the vehicle's, needed only for a takeoff):
        the lines to log and, when an analytic plan starts at this first odometry
        (``first_odometry``), its start time t0 s (its preview is new), else None."""
        lines = (self._fly_takeoff(t_ns / 1e9, state)
                 if self.takeoff_mode and state is not None else [])
        if self.last_t_ns is None and self.guidance.plans == 1 and self.start == \
                'first_odometry' and self.sc.trajectory['type'] in ANALYTIC_TYPES:
            t0 = t_ns / 1e9
            self.guidance = self.replanner.guidance = guidance_from_scenario(self.sc, t0)
            lines.append(('info', f'{self.sc.trajectory["type"]} plan starts at the first '
                                  f'odometry, t = {t0:.3f} s'))
            return lines, t0
        return lines, None

    def reference(self, t_ns: int):
        """(the reference, core FlatOutput, for ``t_ns``; the Replanner's events, once a
        new plan took over before it)."""
        self.last_t_ns = t_ns
        events = self.replanner.step(t_ns / 1e9)
        return self.guidance.sample(t_ns / 1e9), events

    def _fly_takeoff(self, t: float, state) -> Lines:
        """Start the takeoff at the first odometry, feed it the vehicle's state, say what
        it did (core/takeoff.py decides)."""
        lines: Lines = []
        if self.takeoff is None and self.guidance.plans == 1:
            sc, gd = self.sc, self.sc.guidance
            self.takeoff = TakeoffJoin(trajectory_from_config(dict(sc.trajectory)), gd['v_max'],
                                       self.guidance.a_limit, min_height=gd['takeoff.min_height'],
                                       horizon_s=gd['takeoff.horizon_s'],
                                       join_s=gd['takeoff.join_s'],
                                       climb_v_max=gd['takeoff.climb_speed'] or None,
                                       climb_a_max=gd['takeoff.climb_accel'] or None)
            self.guidance.trajectory = self.takeoff
            self.takeoff.update(t, state.b, state.v, self.vehicle_active)   # places it
            if self.takeoff.shift_reason:
                lines.append(('warning', f'takeoff: {self.takeoff.shift_reason}'))
        elif self.takeoff is not None and self.guidance.trajectory is self.takeoff:
            self.takeoff.update(t, state.b, state.v, self.vehicle_active)
        if self.takeoff is not None:
            lines += [('info', f'takeoff: {what}')
                      for _, what in self.takeoff.events[self._events_logged:]]
            self._events_logged = len(self.takeoff.events)
            lines += [('warning', f'takeoff: {what}')
                      for what in self.takeoff.warnings[self._warnings_logged:]]
            self._warnings_logged = len(self.takeoff.warnings)
        return lines

    def path(self, path, n: int, read: Callable[[], tuple]) -> Lines:
        """A Path of ``n`` poses: held (``pending``) until the first odometry gives a time
        or the takeoff is done, rejected with more than ``planning.max_poses``, else
        submitted to the Replanner (``read()`` gives its waypoints, on the worker)."""
        if self.last_t_ns is None or self.taking_off:
            self.pending = path
            return [('info', f'waypoints ({n} poses) held until the '
                             + ('first odometry gives the time to plan from'
                                if self.last_t_ns is None else 'takeoff is done'))]
        if n > self.guidance.max_poses:
            return [('error', f'{REJECTED}waypoints: {n} poses, more than planning.max_poses '
                              f'= {self.guidance.max_poses}; split the Path')]
        rid, t_switch = self.replanner.submit(read, self.last_t_ns / 1e9, n)
        return [('info', f'waypoints #{rid} ({n} poses): planning, to take over at '
                         f't = {t_switch:.3f} s')]

    def take_pending(self):
        """The held Path once it can be planned (else None); it is no longer held."""
        if self.pending is None or self.taking_off:
            return None
        path, self.pending = self.pending, None
        return path

    def describe(self, event: PlanEvent) -> tuple[Lines, object]:
        """The lines of a Replanner event and, for a plan now in force, its payload."""
        if event.kind == 'rejected':
            return [('error', REJECTED + event.message)], None
        if event.kind in ('retrying', 'superseded'):
            return [('warning' if event.kind == 'retrying' else 'info',
                     f'waypoints #{event.request} {event.message}')], None
        traj = event.plan.trajectory
        lines = [('info', f'new plan #{self.guidance.plans}: {len(event.plan.waypoints)} '
                          f'waypoints, t = {traj.t_start:.2f} .. {traj.t_end:.2f} s'
                          + ('' if event.plan.timed else ' (times allocated)')
                          + f', planned in {event.planning_s:.3f} s')]
        lines += [('warning', f'plan adjusted: {note}') for note in event.plan.notes]
        if self.guidance.retime_reason:
            lines.append(('warning', f'plan re-timed: {self.guidance.retime_reason}'))
        return lines, event.payload
