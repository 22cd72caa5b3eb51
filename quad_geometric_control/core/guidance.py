"""Waypoint guidance with replanning (paper §2.2, eq. 2–3), no ROS.

:class:`Guidance` holds the plan being flown. ``sample(t)`` gives the reference at t
with a heading always present. ``replan(...)`` builds a new plan from waypoints that
starts at the *current reference state* — position, velocity, acceleration and jerk at
t_now are the new plan's start conditions — so the reference stays continuous up to
jerk. A plan that cannot be flown raises :class:`PlanRejected` naming the reason, and
the current plan stays in force (STYLE habit 9).
"""
from __future__ import annotations

import math

import numpy as np

from .trajectory import HoverTrajectory, WaypointTrajectory
from .types import FlatOutput, with_heading

# Slack on the speed/acceleration limits when checking a plan with given times: the
# sampled maximum of a polynomial may exceed a limit that its knots satisfy by a hair.
LIMIT_SLACK = 1.05
# A waypoint this close to the current reference is taken as "the start" and dropped.
SAME_POINT_M = 1e-6


class PlanRejected(ValueError):
    """A waypoint list that guidance will not fly; the message gives the reason."""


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
                 order: str = 'snap', a_vehicle: float | None = None):
        self.trajectory = trajectory
        self.v_max = float(v_max)
        self.a_max = float(a_max)
        self.a_vehicle = None if a_vehicle is None else float(a_vehicle)
        self.default_yaw = float(default_yaw)
        self.order = order
        self.plans = 1
        #: Why the last plan was timed with a lower limit than a_max (None: it was not).
        self.retime_reason: str | None = None

    @property
    def a_limit(self) -> float:
        """The acceleration limit plans are held to: min(a_max, a_vehicle), m/s²."""
        if self.a_vehicle is None:
            return self.a_max
        return min(self.a_max, self.a_vehicle)

    def sample(self, t: float) -> FlatOutput:
        """Reference at t (NED), heading filled in (plan's, else held default)."""
        return with_heading(self.trajectory.sample(t), self.default_yaw)

    def replan(self, points_ned, times_s, yaws_ned, t_now: float):
        """Replace the plan by one through ``points_ned`` starting from the reference at
        ``t_now``. ``times_s`` absolute arrival times (s) or None (allocate from the
        limits); ``yaws_ned`` headings (rad) or None (hold the current heading).

        Returns the new trajectory; raises PlanRejected (plan unchanged) otherwise.
        """
        pts = np.asarray(points_ned, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
            raise PlanRejected(f'waypoints: need an (n, 3) array of points, got shape {pts.shape}')
        if not np.all(np.isfinite(pts)):
            raise PlanRejected('waypoints: positions must be finite')
        for name, seq in (('times', times_s), ('yaws', yaws_ned)):
            if seq is None:
                continue
            arr = np.asarray(seq, dtype=float)
            if arr.shape != (pts.shape[0],):
                raise PlanRejected(f'waypoints: {name} must have one entry per point '
                                   f'({pts.shape[0]}), got shape {arr.shape}')
            if not np.all(np.isfinite(arr)):
                raise PlanRejected(f'waypoints: {name} must be finite')
        now = self.sample(t_now)
        start_derivs = (now.v, now.a, now.j)
        if times_s is not None:
            ts = np.asarray(times_s, dtype=float)
            if not np.all(np.isfinite(ts)):
                raise PlanRejected('waypoints: times must be finite')
            if ts[0] <= t_now:
                raise PlanRejected(f'waypoints: first arrival time {ts[0]:.3f} s is not in the '
                                   f'future (now {t_now:.3f} s)')
            bad = np.nonzero(np.diff(ts) <= 0.0)[0]
            if bad.size:
                i = int(bad[0]) + 1
                raise PlanRejected(f'waypoints: times must increase; poses[{i}] at {ts[i]:.3f} s '
                                   f'is not after poses[{i - 1}] at {ts[i - 1]:.3f} s')
        keep_yaw = yaws_ned is None
        yaw_now = now.yaw
        yaws = None if keep_yaw else np.asarray(yaws_ned, dtype=float)
        # the plan starts where the reference is now
        all_pts = np.vstack([now.b, pts])
        if np.linalg.norm(pts[0] - now.b) < SAME_POINT_M:
            all_pts = np.vstack([now.b, pts[1:]]) if len(pts) > 1 else None
            if times_s is not None:
                ts = ts[1:]
            if yaws is not None:
                yaws = yaws[1:]
            if all_pts is None:
                raise PlanRejected('waypoints: the only waypoint is where the vehicle already is')
        all_yaws = None
        start_yaw = None
        if yaws is not None:
            # unwrap relative to the current heading: the shortest turn
            seq = np.unwrap(np.concatenate([[yaw_now], yaws]))
            all_yaws = seq
            start_yaw = (now.yaw_rate, now.yaw_acc)
        a_lim = self.a_limit
        if not a_lim > 0.0:
            raise PlanRejected('waypoints: the vehicle has no thrust to spare for '
                               f'acceleration (a_vehicle = {self.a_vehicle:g} m/s²)')
        retime = None
        if a_lim < self.a_max:
            retime = (f'a_max = {self.a_max:g} m/s² exceeds what the thrust allows '
                      f'({self.a_vehicle:.2f} m/s² = {ACCEL_MARGIN:g} (f_max/m - g)); '
                      f'timing with {a_lim:.2f} m/s²')
        try:
            if times_s is None:
                traj = WaypointTrajectory.from_limits(
                    all_pts, self.v_max, a_lim, t0=t_now, yaws=all_yaws, order=self.order,
                    start_derivs=start_derivs, start_yaw_derivs=start_yaw)
            else:
                traj = WaypointTrajectory(np.concatenate([[t_now], ts]), all_pts, yaws=all_yaws,
                                          order=self.order, start_derivs=start_derivs,
                                          start_yaw_derivs=start_yaw)
                v, a = traj.max_speed_accel()
                if v > self.v_max * LIMIT_SLACK:
                    raise PlanRejected(f'waypoints: the timed plan needs {v:.2f} m/s, beyond '
                                       f'v_max = {self.v_max:g} m/s')
                if a > self.a_max * LIMIT_SLACK:
                    raise PlanRejected(f'waypoints: the timed plan needs {a:.2f} m/s², beyond '
                                       f'a_max = {self.a_max:g} m/s²')
                if a > a_lim * LIMIT_SLACK:
                    raise PlanRejected(f'waypoints: the timed plan needs {a:.2f} m/s², beyond '
                                       f'what the thrust allows ({a_lim:.2f} m/s²)')
                retime = None
        except PlanRejected:
            raise
        except ValueError as exc:
            raise PlanRejected(f'waypoints: {exc}') from None
        if keep_yaw and not math.isclose(yaw_now, self.default_yaw):
            self.default_yaw = float(yaw_now)  # hold the heading we are flying
        self.trajectory = traj
        self.plans += 1
        self.retime_reason = retime
        return traj


def hover_plan(point_ned, yaw=None) -> HoverTrajectory:
    """A plan that holds a point (for guidance that waits for waypoints)."""
    return HoverTrajectory(point_ned, yaw=yaw)
