"""Waypoint guidance with replanning (paper §2.2, eq. 2–3), no ROS.

:class:`Guidance` holds the plan being flown. ``sample(t)`` gives the reference at t
with a heading always present. ``plan(...)`` builds a new plan from waypoints that starts
at the *reference state at the plan's start time* — position, velocity, acceleration and
jerk there are the new plan's start conditions — so the reference stays continuous up to
jerk; ``install`` puts it in force, ``replan`` does both. The rules a plan obeys
(sanity bounds, geofence, near-duplicates, time floor, excursion bound, any start state)
are core/planning.py's. A plan that cannot be flown raises :class:`PlanRejected` naming
the reason, and the current plan stays in force (STYLE habit 9).

:class:`Replanner` plans on a worker thread, so that the thread answering odometry never
waits for planning (issue 13: a 10,000-pose Path stalled the chain for 18 s). The plan
takes over at a *switch time* t_s chosen when the Path arrives, ahead of the latest
odometry stamp; it starts from the reference state at t_s, so the reference is
continuous across the switch however long the planning took. Until then the current
plan keeps flying. A plan that is not ready before the odometry stamps pass t_s missed
its deadline and is rejected; a newer Path supersedes one still being planned.
"""
from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .planning import (LIMIT_SLACK, MAX_DISTANCE_M, MAX_POSES, MERGE_DISTANCE_M, Geofence,
                       Plan, PlanLimits, PlanRejected, plan_waypoints)
from .trajectory import HoverTrajectory
from .types import FlatOutput, with_heading

__all__ = ['Guidance', 'PlanRejected', 'Replanner', 'PlanEvent', 'vehicle_accel_limit',
           'hover_plan', 'ACCEL_MARGIN', 'LIMIT_SLACK']

#: Fraction of the vehicle's spare vertical acceleration a plan may use; the rest is left
#: to the feedback terms of eq. (17) (disturbances, tracking errors).
ACCEL_MARGIN = 0.7


def vehicle_accel_limit(f_max: float, mass: float, g: float,
                        margin: float = ACCEL_MARGIN) -> float:
    """Largest reference acceleration the thrust can follow in every direction, m/s².

    Eq. (17) at zero error needs ‖m g e3 − m a_d‖ ≤ f_max; the worst direction is straight
    up (NED −e3), m (g + |a_d|) ≤ f_max, so |a_d| ≤ f_max/m − g. ``margin`` keeps part of
    it for feedback. Returns 0 when the vehicle cannot hover (f_max ≤ m g).
    """
    return max(0.0, margin * (float(f_max) / float(mass) - float(g)))


class Guidance:
    """The plan in force plus replanning.

    trajectory : the initial plan (any core trajectory: helix, hover, waypoints, ...).
    v_max, a_max : limits (m/s, m/s²) for time allocation and for checking given times.
    default_yaw : heading (NED, rad) when the plan carries none.
    order : 'snap' or 'jerk' for replanned waypoint trajectories.
    a_vehicle : what the thrust allows (:func:`vehicle_accel_limit`), m/s², or None. When
        a_max exceeds it, allocated plans are timed with a_vehicle instead and
        :attr:`retime_reason` says so (the node logs it); timed plans beyond it are
        rejected.
    """

    def __init__(self, trajectory, v_max: float, a_max: float, default_yaw: float = 0.0,
                 order: str = 'snap', a_vehicle: float | None = None,
                 merge_m: float = MERGE_DISTANCE_M, max_distance_m: float = MAX_DISTANCE_M,
                 max_poses: int = MAX_POSES, geofence: Geofence | None = None):
        self.trajectory = trajectory
        self.v_max = float(v_max)
        self.a_max = float(a_max)
        self.a_vehicle = None if a_vehicle is None else float(a_vehicle)
        self.default_yaw = float(default_yaw)
        self.order = order
        self.merge_m = float(merge_m)
        self.max_distance_m = float(max_distance_m)
        self.max_poses = int(max_poses)
        self.geofence = geofence
        self.plans = 1
        #: Why the last plan was timed with a lower limit than a_max (None: it was not).
        self.retime_reason: str | None = None

    @property
    def a_limit(self) -> float:
        """The acceleration limit plans are held to: min(a_max, a_vehicle), m/s²."""
        if self.a_vehicle is None:
            return self.a_max
        return min(self.a_max, self.a_vehicle)

    @property
    def limits(self) -> PlanLimits:
        """What plans are held to now (core/planning.py)."""
        return PlanLimits(v_max=self.v_max, a_max=self.a_max, a_vehicle=self.a_vehicle,
                          merge_m=self.merge_m, max_distance_m=self.max_distance_m,
                          max_poses=self.max_poses, geofence=self.geofence)

    def sample(self, t: float) -> FlatOutput:
        """Reference at t (NED), heading filled in (plan's, else held default)."""
        return with_heading(self.trajectory.sample(t), self.default_yaw)

    def plan(self, points_ned, times_s, yaws_ned, t_start: float,
             deadline: Callable[[], None] | None = None) -> Plan:
        """A plan through ``points_ned`` (n, 3) that takes over from the current plan at
        ``t_start`` (s), starting from its reference state there. ``times_s`` absolute
        arrival times (s) or None (allocate from the limits); ``yaws_ned`` headings (rad)
        or None (hold the current heading). Changes nothing (safe on a worker thread
        while the current plan flies); raises PlanRejected with the reason."""
        now = self.sample(t_start)
        limits = self.limits
        if not limits.a_limit > 0.0:
            raise PlanRejected('waypoints: the vehicle has no thrust to spare for '
                               f'acceleration (a_vehicle = {self.a_vehicle:g} m/s²)')
        try:
            plan = plan_waypoints(now, points_ned, times_s, yaws_ned, limits, self.order,
                                  deadline)
        except PlanRejected:
            raise
        except ValueError as exc:
            raise PlanRejected(f'waypoints: {exc}') from None
        return plan

    def install(self, plan: Plan, yaws_given: bool) -> None:
        """Put ``plan`` in force (from its start time on)."""
        if not yaws_given:
            yaw_now = self.sample(plan.trajectory.t_start).yaw
            if not math.isclose(yaw_now, self.default_yaw):
                self.default_yaw = float(yaw_now)  # hold the heading we are flying
        self.trajectory = plan.trajectory
        self.plans += 1
        self.retime_reason = None
        if not plan.timed and self.a_limit < self.a_max:
            self.retime_reason = (
                f'a_max = {self.a_max:g} m/s² exceeds what the thrust allows '
                f'({self.a_vehicle:.2f} m/s² = {ACCEL_MARGIN:g} (f_max/m - g)); timing with '
                f'{self.a_limit:.2f} m/s²')

    def replan(self, points_ned, times_s, yaws_ned, t_now: float):
        """:meth:`plan` from ``t_now`` and :meth:`install`: returns the new trajectory;
        raises PlanRejected (plan unchanged) otherwise."""
        plan = self.plan(points_ned, times_s, yaws_ned, t_now)
        self.install(plan, yaws_ned is not None)
        return plan.trajectory


def hover_plan(point_ned, yaw=None) -> HoverTrajectory:
    """A plan that holds a point (for guidance that waits for waypoints)."""
    return HoverTrajectory(point_ned, yaw=yaw)


# ============================================================================ the worker
#: The switch time is at least this many predicted planning times ahead (in plan time).
LEAD_SAFETY = 3.0
#: Starting estimates of the planning time: fixed part and per pose (wall s); each plan
#: measured updates them (a moving start costs a braking search and a direct attempt
#: whatever the pose count: ~0.1–0.5 s on the 2-core test machine under load).
_WALL_FIXED_S, _WALL_PER_POSE_S = 0.1, 1e-3
#: Paths of at least this many poses teach the per-pose planning time.
_LEARN_PER_POSE_FROM = 50
#: The sim-time rate (plan seconds per wall second) is measured over this much wall time.
_RATE_WINDOW_S = 0.5


class _Superseded(Exception):
    """Raised inside the worker when a newer Path has replaced the one being planned."""


@dataclass
class _Request:
    id: int
    read: Callable[[], tuple]
    t_now: float
    t_switch: float
    n_poses: int
    cancelled: bool = False
    retried: bool = False


@dataclass(frozen=True)
class PlanEvent:
    """What happened to a Path, for the caller to log (on its own thread).

    kind : 'installed' (the plan is in force from ``t_switch``), 'rejected' (the reason
        is ``message``; the current plan keeps flying), 'superseded' (a newer Path came
        before this one was in force) or 'retrying' (it missed its switch time and is
        planned once more, for the new ``t_switch``).
    """

    kind: str
    request: int
    message: str
    t_switch: float
    plan: Plan | None = None
    payload: object = None
    planning_s: float = 0.0
    n_poses: int = 0


class Replanner:
    """Plans Paths for ``guidance`` on a worker thread; the caller's thread never waits.

    * :meth:`submit` (caller's thread, when a Path arrives) queues a request with a
      switch time t_s = latest stamp + lead, lead = max(``lead_s``, LEAD_SAFETY × (plan
      time per wall second, measured) × (predicted planning time for its poses, measured)).
      A newer request supersedes a pending one, even a finished one not yet in force.
    * :meth:`step` (caller's thread, at every stamp t, before ``guidance.sample(t)``):
      installs a finished plan once t ≥ t_s, and returns the events to log. The plan
      starts from the reference at t_s, so the reference is continuous at the switch.
    * A plan whose switch time the stamps pass before it is ready would not be
      continuous: the worker stops it (it checks between the planner's steps) and plans
      it once more with the lead its measured time calls for; if that one misses too, or
      planning takes longer than ``timeout_s`` of wall time, the Path is rejected.

    ``prepare(plan, points_ned)`` (optional) runs on the worker after planning, for
    whatever the caller wants built off its thread (the node: the planned_path and marker
    messages); its result comes back as the event's ``payload``.
    """

    def __init__(self, guidance: 'Guidance', lead_s: float = 0.2, timeout_s: float = 5.0,
                 prepare: Callable | None = None, wall: Callable[[], float] = time.monotonic):
        self.guidance = guidance
        self.lead_s = float(lead_s)
        self.timeout_s = float(timeout_s)
        self._prepare = prepare
        self._wall = wall
        self._cv = threading.Condition()
        self._request: _Request | None = None
        self._running: _Request | None = None
        self._ready: tuple | None = None
        self._events: deque[PlanEvent] = deque()
        self._t_last = -math.inf
        self._next_id = 1
        self._closed = False
        self._wall_fixed, self._wall_per_pose = _WALL_FIXED_S, _WALL_PER_POSE_S
        self._rate = 1.0
        self._rate_anchor: tuple[float, float] | None = None
        self._thread = threading.Thread(target=self._work, name='replanner', daemon=True)
        self._thread.start()

    # -- the caller's thread ------------------------------------------------------------
    def lead(self, n_poses: int) -> float:
        """Plan time between a Path's arrival and its switch time for ``n_poses``, s."""
        predicted = self._wall_fixed + self._wall_per_pose * max(int(n_poses), 1)
        return max(self.lead_s, LEAD_SAFETY * self._rate * predicted)

    def submit(self, read: Callable[[], tuple], t_now: float, n_poses: int) -> tuple[int, float]:
        """Queue a Path: ``read()`` (called on the worker) returns (points_ned, times_s or
        None, yaws_ned or None) or raises ValueError naming what is wrong. ``t_now`` is
        the latest stamp (s). Returns (request id, switch time)."""
        with self._cv:
            rid = self._next_id
            self._next_id += 1
            t_switch = max(float(t_now), self._t_last) + self.lead(n_poses)
            for old in (self._request, self._running):
                if old is not None and not old.cancelled:
                    old.cancelled = True
                    self._events.append(PlanEvent('superseded', old.id, f'superseded by Path '
                                                  f'#{rid} before it was in force',
                                                  old.t_switch, n_poses=old.n_poses))
            if self._ready is not None:
                old = self._ready[0]
                self._events.append(PlanEvent('superseded', old.id, f'superseded by Path '
                                              f'#{rid} before it was in force', old.t_switch,
                                              n_poses=old.n_poses))
                self._ready = None
            self._request = _Request(rid, read, float(t_now), t_switch, int(n_poses))
            self._cv.notify_all()
        return rid, t_switch

    def step(self, t: float) -> list[PlanEvent]:
        """Call at every stamp t (s) before sampling guidance: installs a ready plan whose
        switch time has come; returns what happened since the last call."""
        t = float(t)
        now = self._wall()
        with self._cv:
            t_prev, self._t_last = self._t_last, t
            if self._rate_anchor is None or t < self._rate_anchor[0]:
                self._rate_anchor = (t, now)
            elif now - self._rate_anchor[1] >= _RATE_WINDOW_S:
                t_a, w_a = self._rate_anchor
                self._rate = min(max((t - t_a) / (now - w_a), 0.05), 100.0)
                self._rate_anchor = (t, now)
            if self._ready is not None and t >= self._ready[0].t_switch:
                req, plan, payload, wall_s, yaws_given = self._ready
                self._ready = None
                if t_prev > req.t_switch:     # published past t_s before it was ready
                    self._events.append(self._missed(req, t_prev, wall_s))
                else:
                    self.guidance.install(plan, yaws_given)
                    self._events.append(PlanEvent(
                        'installed', req.id, f'plan #{self.guidance.plans} in force from '
                        f't = {req.t_switch:.3f} s', req.t_switch, plan, payload, wall_s,
                        req.n_poses))
            out = list(self._events)
            self._events.clear()
        return out

    def idle(self) -> bool:
        """True when nothing is queued, being planned or waiting for its switch time."""
        with self._cv:
            return self._request is None and self._running is None and self._ready is None

    def close(self) -> None:
        with self._cv:
            self._closed = True
            if self._running is not None:
                self._running.cancelled = True
            self._cv.notify_all()
        self._thread.join(timeout=2.0)

    # -- the worker -----------------------------------------------------------------------
    def _missed(self, req: _Request, t_seen: float, wall_s: float) -> PlanEvent:
        return PlanEvent('rejected', req.id, f'waypoints: planning missed its deadline: the plan '
                         f'was due at t = {req.t_switch:.3f} s (lead {req.t_switch - req.t_now:.3f}'
                         f' s), the odometry reached t = {t_seen:.3f} s after {wall_s:.3f} s of '
                         'planning; send fewer poses or raise planning.lead_s',
                         req.t_switch, planning_s=wall_s, n_poses=req.n_poses)

    def _work(self) -> None:
        while True:
            with self._cv:
                while self._request is None and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                req, self._request = self._request, None
                self._running = req
            w0 = self._wall()

            def deadline(req=req, w0=w0):
                if req.cancelled:
                    raise _Superseded()
                if self._t_last > req.t_switch:
                    raise _Missed(self._t_last, self._wall() - w0)
                if self._wall() - w0 > self.timeout_s:
                    raise PlanRejected(f'waypoints: planning took longer than '
                                       f'planning.timeout_s = {self.timeout_s:g} s')

            result = None
            try:
                points, times, yaws = req.read()
                deadline()
                plan = self.guidance.plan(points, times, yaws, req.t_switch, deadline)
                payload = None if self._prepare is None else self._prepare(plan, points)
                deadline()
                result = ('ready', plan, payload, yaws is not None)
            except _Superseded:
                pass
            except _Missed as exc:
                result = ('missed', exc.t_seen, exc.wall_s)
                if not req.retried:
                    with self._cv:
                        self._learn(req.n_poses, exc.wall_s)
                        self._running = None
                        if not req.cancelled and self._request is None and not self._closed:
                            t_switch = self._t_last + self.lead(req.n_poses)
                            self._request = _Request(req.id, req.read, self._t_last, t_switch,
                                                     req.n_poses, retried=True)
                            self._events.append(PlanEvent(
                                'retrying', req.id, f'missed its switch time t = '
                                f'{req.t_switch:.3f} s after {exc.wall_s:.3f} s of planning; '
                                f'planning again to take over at t = {t_switch:.3f} s',
                                t_switch, planning_s=exc.wall_s, n_poses=req.n_poses))
                    continue
            except ValueError as exc:          # PlanRejected, MessageError
                result = ('rejected', str(exc))
            except Exception as exc:  # noqa: BLE001 - the worker must outlive any bug
                result = ('rejected', f'waypoints: planning failed: {type(exc).__name__}: {exc}')
            wall_s = self._wall() - w0
            with self._cv:
                self._running = None
                if req.cancelled or result is None:
                    continue
                self._learn(req.n_poses, wall_s)
                if result[0] == 'ready':
                    self._ready = (req, result[1], result[2], wall_s, result[3])
                elif result[0] == 'missed':
                    self._events.append(self._missed(req, result[1], result[2]))
                else:
                    self._events.append(PlanEvent('rejected', req.id, result[1], req.t_switch,
                                                  planning_s=wall_s, n_poses=req.n_poses))

    def _learn(self, n_poses: int, wall_s: float) -> None:
        """Update the planning-time model fixed + per_pose × n from one measured plan
        (upward at once, downward slowly: a lead too short costs a retry, one too long
        only delays the switch). Small Paths teach the fixed part, large ones the rest."""
        n = max(int(n_poses), 1)
        if n >= _LEARN_PER_POSE_FROM:
            per_pose = max(wall_s - self._wall_fixed, 0.0) / n
            self._wall_per_pose = per_pose if per_pose > self._wall_per_pose else \
                0.8 * self._wall_per_pose + 0.2 * per_pose
        fixed = max(wall_s - self._wall_per_pose * n, 0.01)
        self._wall_fixed = fixed if fixed > self._wall_fixed else \
            0.8 * self._wall_fixed + 0.2 * fixed


class _Missed(Exception):
    def __init__(self, t_seen: float, wall_s: float):
        super().__init__()
        self.t_seen, self.wall_s = t_seen, wall_s

