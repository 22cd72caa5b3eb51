"""Waypoint plans that stay near their waypoints, from any start state (no ROS).

The paper asks for a C² trajectory through the waypoints (§2.2, eq. 2); it says nothing
about what a vehicle should do with waypoints a user or a program sends while it flies.
:func:`plan_waypoints` is what guidance does with them (our addition, README "Where we
depart from the paper"). It returns a :class:`Plan` or raises :class:`PlanRejected` with
the reason; it never returns a plan that breaks these rules:

* **Sanity bounds and geofence.** No waypoint farther than ``max_distance_m`` (1 km) from
  the origin of the world frame; with a :class:`Geofence`, every waypoint and every
  sample of the plan inside it.
* **Near-duplicates.** Consecutive waypoints closer than ``merge_m`` (1 cm: the order of
  the position-tracking error of the paper's gains, README "Results"; closer than that
  two waypoints are the same place for this vehicle) are one waypoint: without arrival
  times the earlier is dropped; with times the vehicle holds there (it comes to rest at
  the first time and leaves at the second). Waypoints within ``merge_m`` of the start are
  dropped (untimed).
* **A time floor.** Allocated segment times come from a rest-to-rest trapezoidal speed
  profile, and no segment gets less than :data:`TIME_FLOOR_RATIO` of a neighbour's time
  (``trajectory.neighbour_floor``).
* **A bounded excursion.** Let the *start region* be the braking manoeuvre from the
  start state (below) and H the convex hull of the start region and the waypoints. No
  point of an accepted plan is farther than δ from H, with
  δ = min(:data:`EXCURSION_MAX_M`, :data:`EXCURSION_FRACTION` × L) (0.25 m, 10 %), L the
  longest segment of the polyline start → w₁ → … → wₙ (as given), and never below
  :data:`EXCURSION_MIN_M` (1 mm). A plan that
  would stray further is re-timed: it comes to rest at the waypoint next to the
  stray (a piece that starts and ends at rest on one segment is the straight line
  between its knots, so in the limit the plan is the polyline itself, always inside H).
  With given arrival times the stops keep the times; if the limits then fail, the Path
  is rejected. A vehicle outside the geofence (it was enabled in flight) may be sent
  back in: the way to the first waypoint is not fence-checked.
* **Any start state.** When the vehicle moves, the start region is where it can stop:
  the minimum-snap segment from (b₀, v₀, a₀, j₀) to rest with a free end point (its
  optimum has b⁽⁷⁾ = 0 at the end, so it is of degree 6), timed as short as v_max and
  a_max allow. With a₀ = j₀ = 0 it runs straight along v₀ for
  :data:`BRAKING_DISTANCE_FACTOR` × v₀²/(2 a_max) (15/8 for minimum snap, 3/2 for
  minimum jerk: more than a bang-bang stop, because the deceleration ramps up and down);
  with a₀, j₀ ≠ 0 it bends the way they point. A direct plan from the start state (time scaling that keeps v₀, a₀, j₀) is
  tried first; if no time scaling fits the limits, or the first segment strays, the
  plan brakes first and then flies rest-to-rest. A start state beyond the limits (e.g.
  leaving the paper's helix, whose centripetal acceleration is 5.9 m/s²) always brakes
  first, with the limits raised to what the start state needs while braking. So a Path
  is never rejected for the start state alone.

Excursions are checked on samples of each segment against the hull of the knots next to
it (and the start region near the start): a subset of H, so the check is conservative.
Samples are dense enough that the plan cannot move more than
:data:`SAMPLE_MARGIN` × δ between two of them, and that margin is added to every sampled
distance, so the bound holds between samples too.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .hull import hull_distance, segment_distance
from .trajectory import (WaypointTrajectory, _horner_tables, _segment_max_norms,
                         allocate_times)
from .types import FlatOutput

__all__ = ['PlanRejected', 'Geofence', 'PlanLimits', 'Plan', 'plan_waypoints',
           'braking_manoeuvre', 'MERGE_DISTANCE_M', 'EXCURSION_FRACTION', 'EXCURSION_MAX_M',
           'MAX_DISTANCE_M', 'TIME_FLOOR_RATIO', 'MAX_POSES', 'BRAKING_DISTANCE_FACTOR',
           'EXCURSION_MIN_M',
           'excursion_bound', 'Braking']

#: Consecutive waypoints closer than this are one (m); the default of
#: ``planning.merge_distance``.
MERGE_DISTANCE_M = 0.01
#: δ = max(EXCURSION_MIN_M, min(EXCURSION_MAX_M, EXCURSION_FRACTION × longest segment)).
EXCURSION_FRACTION = 0.1
EXCURSION_MAX_M = 0.25
#: A millimetre: far below what the vehicle tracks, and a floor for paths of
#: sub-millimetre segments (a moving vehicle sent back to where it is).
EXCURSION_MIN_M = 1e-3
#: No waypoint farther than this from the origin (m): ``planning.max_distance``.
MAX_DISTANCE_M = 1000.0
#: No allocated segment gets less than this fraction of a neighbour's time.
TIME_FLOOR_RATIO = 0.5
#: Most poses a Path may have: ``planning.max_poses``.
MAX_POSES = 1000
#: Slack on the limits for plans with given times: the sampled maximum of a polynomial may
#: exceed a limit that its knots satisfy by a hair.
LIMIT_SLACK = 1.05
#: Braking distance of the start region over v₀²/(2 a_max) for a start with a₀ = j₀ = 0
#: (a_max binds), by order: the degree-6 (snap) and degree-4 (jerk) stops ramp their
#: deceleration up and down, so they need more room than a bang-bang stop (factor 1).
#: Measured to 1e-6 by test_planning.py.
BRAKING_DISTANCE_FACTOR = {'snap': 15.0 / 8.0, 'jerk': 3.0 / 2.0}
#: Fraction of δ a plan may move between two check samples (added to every distance).
SAMPLE_MARGIN = 0.1
_MIN_SAMPLES, _MAX_SAMPLES = 16, 2048
#: Samples of the braking manoeuvre that span the start region in the check.
REGION_SAMPLES = 5
#: A start derivative below this (SI) counts as zero: the vehicle is at rest; so does a
#: start state whose braking manoeuvre ends within _STOP_MIN_M of where it begins.
_AT_REST = 1e-9
_STOP_MIN_M = 1e-6
_ORDER_R = {'snap': 4, 'jerk': 3}


class PlanRejected(ValueError):
    """A waypoint list that guidance will not fly; the message gives the reason."""


@dataclass(frozen=True)
class Geofence:
    """Where plans may go: a vertical cylinder about the origin and an altitude band.

    max_horizontal_m : largest horizontal distance from the origin, m.
    altitude_min_m, altitude_max_m : altitude band, m, up positive (altitude = −z NED).
    """

    max_horizontal_m: float = math.inf
    altitude_min_m: float = -math.inf
    altitude_max_m: float = math.inf

    def __post_init__(self):
        if not self.max_horizontal_m > 0.0:
            raise ValueError(f'geofence.max_horizontal must be > 0, got {self.max_horizontal_m}')
        if not self.altitude_min_m < self.altitude_max_m:
            raise ValueError('geofence.altitude_min must be below geofence.altitude_max, got '
                             f'{self.altitude_min_m} and {self.altitude_max_m}')

    def outside(self, b_ned) -> np.ndarray:
        """(N,) True where a position (N, 3) NED is outside the fence."""
        b = np.atleast_2d(np.asarray(b_ned, dtype=float))
        alt = -b[:, 2]
        return ((np.hypot(b[:, 0], b[:, 1]) > self.max_horizontal_m)
                | (alt < self.altitude_min_m) | (alt > self.altitude_max_m))

    def why(self, b_ned) -> str:
        """Which limit a position outside the fence breaks."""
        b = np.asarray(b_ned, dtype=float)
        horizontal, alt = math.hypot(b[0], b[1]), -b[2]
        if horizontal > self.max_horizontal_m:
            return (f'{horizontal:.1f} m from the origin horizontally, beyond '
                    f'geofence.max_horizontal = {self.max_horizontal_m:g} m')
        return (f'at altitude {alt:.1f} m, outside geofence.altitude_min .. altitude_max = '
                f'{self.altitude_min_m:g} .. {self.altitude_max_m:g} m')


@dataclass(frozen=True)
class PlanLimits:
    """Everything a plan is held to.

    v_max, a_max : speed and acceleration limits, m/s, m/s² (``a_max`` as configured).
    a_vehicle : what the thrust allows (guidance.vehicle_accel_limit), m/s², or None;
        plans are held to min(a_max, a_vehicle).
    merge_m : near-duplicate distance, m.  max_distance_m : sanity bound, m.
    max_poses : most waypoints in one Path.  geofence : a :class:`Geofence` or None.
    """

    v_max: float
    a_max: float
    a_vehicle: float | None = None
    merge_m: float = MERGE_DISTANCE_M
    max_distance_m: float = MAX_DISTANCE_M
    max_poses: int = MAX_POSES
    geofence: Geofence | None = None

    @property
    def a_limit(self) -> float:
        return self.a_max if self.a_vehicle is None else min(self.a_max, self.a_vehicle)


@dataclass(frozen=True)
class Plan:
    """An accepted plan.

    trajectory : the plan (WaypointTrajectory), starting at the start state's time.
    bound_m : its excursion bound δ, m.  excursion_m : the largest checked distance from
        the hull (with the sampling margin), m, ≤ bound_m.
    stops : indices into the given waypoints where the plan comes to rest.
    braking : the start region (the braking manoeuvre from the start state), or None
        when the start is at rest.  braked : whether the plan begins with it.
    timed : whether arrival times were given.
    notes : what was changed and why, one sentence each (guidance logs them).
    waypoints : the waypoints flown (NED, after merging).
    """

    trajectory: WaypointTrajectory
    bound_m: float
    excursion_m: float
    stops: tuple[int, ...]
    braking: WaypointTrajectory | None
    braked: bool
    timed: bool
    notes: tuple[str, ...]
    waypoints: np.ndarray = field(repr=False)

    def start_region(self, n: int = REGION_SAMPLES) -> np.ndarray:
        """(n, 3) samples of the braking manoeuvre (one point when at rest), NED, m."""
        if self.braking is None:
            return self.trajectory.sample(self.trajectory.t_start).b[None, :]
        b = self.braking
        return b.sample_many(np.linspace(b.t_start, b.t_end, n))['b']


def excursion_bound(start_b, waypoints) -> float:
    """δ = max(EXCURSION_MIN_M, min(EXCURSION_MAX_M, EXCURSION_FRACTION × L)), m; L the
    longest segment of the polyline start → waypoints (as given, before merging)."""
    poly = np.vstack([np.asarray(start_b, dtype=float)[None, :],
                      np.asarray(waypoints, dtype=float)])
    longest = float(np.max(np.linalg.norm(np.diff(poly, axis=0), axis=1), initial=0.0))
    return max(EXCURSION_MIN_M, min(EXCURSION_MAX_M, EXCURSION_FRACTION * longest))


# ============================================================================ the start
@dataclass(frozen=True)
class Braking:
    """The braking manoeuvre: a trajectory to rest (None when it would end within a
    micrometre of its start: at rest for planning), its end point and heading."""

    trajectory: WaypointTrajectory | None
    b_stop: np.ndarray
    yaw_stop: float | None
    ratio: float   # max(max|v|/V, sqrt(max|a|/A)) of the chosen timing; ≤ 1 when it fits


def _free_end_coefs(x0: np.ndarray, d0: np.ndarray, Ts: np.ndarray, r: int) -> np.ndarray:
    """Normalised-time coefficients (K, 2r, C) of the minimum-∫|x^(r)|² segment of each
    duration T in Ts (K,) from x0 (C,) with start derivatives d0 (r−1, C) to rest, its end
    value free: the optimum has x^(2r−1)(T) = 0, so it is the degree-(2r−2) polynomial
    whose r−1 end derivatives vanish (the top coefficient is 0)."""
    Ts = np.asarray(Ts, dtype=float)
    C = x0.shape[0]
    coef = np.zeros((Ts.size, 2 * r, C))
    coef[:, 0] = x0
    for d in range(1, r):
        coef[:, d] = d0[d - 1][None, :] * (Ts ** d)[:, None] / math.factorial(d)
    unknown = list(range(r, 2 * r - 1))
    A = np.array([[math.perm(i, d) for i in unknown] for d in range(1, r)], dtype=float)
    rhs = -np.stack([sum(math.perm(i, d) * coef[:, i] for i in range(d, r))
                     for d in range(1, r)], axis=1)                 # (K, r−1, C)
    coef[:, r:2 * r - 1] = np.linalg.solve(A, rhs)
    return coef


def braking_manoeuvre(start: FlatOutput, v_lim: float, a_lim: float, order: str = 'snap',
                      with_yaw: bool = False) -> Braking:
    """The shortest free-end minimum-snap (or -jerk) stop from ``start`` whose speed and
    acceleration stay within v_lim, a_lim (m/s, m/s²); if none does (a start state
    beyond what the limits allow), the timing that needs the least excess (``ratio``).
    The heading comes to rest the same way when ``with_yaw``. The durations are searched
    on a log grid and refined in rounds, each round one vectorised evaluation."""
    r = _ORDER_R[order]
    d0 = np.array([start.v, start.a, start.j][:r - 1], dtype=float)
    b0 = np.asarray(start.b, dtype=float)

    def ratios(Ts: np.ndarray) -> np.ndarray:
        H = _horner_tables(_free_end_coefs(b0, d0, Ts, r), Ts)
        v = _segment_max_norms(H[:, :, 1, :3])
        a = _segment_max_norms(H[:, :, 2, :3])
        return np.maximum(v / v_lim, np.sqrt(a / a_lim))

    Ts = np.logspace(-2.5, 2.5, 41)
    gs = ratios(Ts)
    fit = np.flatnonzero(gs <= 1.0)
    if fit.size and fit[0] > 0:
        lo, hi = Ts[fit[0] - 1], Ts[fit[0]]       # ratio(lo) > 1 ≥ ratio(hi)
        for _ in range(4):                        # 17 points a round: 16⁴ narrower
            grid = np.geomspace(lo, hi, 17)
            g = ratios(grid)
            i = int(np.flatnonzero(g <= 1.0)[0]) if np.any(g <= 1.0) else 16
            lo, hi = grid[max(i - 1, 0)], grid[i]
        T = hi
    elif fit.size:
        T = Ts[0]
    else:                                          # least excess
        i = int(np.argmin(gs))
        lo, hi = Ts[max(i - 1, 0)], Ts[min(i + 1, Ts.size - 1)]
        for _ in range(4):
            grid = np.geomspace(lo, hi, 17)
            j = int(np.argmin(ratios(grid)))
            lo, hi = grid[max(j - 1, 0)], grid[min(j + 1, 16)]
        T = math.sqrt(lo * hi)
    coef = _free_end_coefs(b0, d0, np.array([T]), r)[0]
    b_stop = coef[:, :3].sum(axis=0)
    kw = {}
    yaw_stop = None
    if with_yaw:
        yd0 = np.array([start.yaw_rate, start.yaw_acc, 0.0][:r - 1], dtype=float)
        yc = _free_end_coefs(np.array([start.yaw]), yd0[:, None], np.array([T]), r)[0]
        yaw_stop = float(yc.sum())
        kw = dict(yaws=[start.yaw, yaw_stop], start_yaw_derivs=yd0)
    ratio = float(ratios(np.array([T]))[0])
    if np.linalg.norm(b_stop - b0) < _STOP_MIN_M:
        return Braking(None, b_stop, yaw_stop, ratio)
    traj = WaypointTrajectory([start.t, start.t + T], [b0, b_stop], order=order,
                              start_derivs=d0, **kw)
    return Braking(traj, b_stop, yaw_stop, ratio)


# ============================================================================ the inputs
def _validated(points, times, yaws, max_poses: int):
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
        raise PlanRejected(f'waypoints: need an (n, 3) array of points, got shape {pts.shape}')
    if pts.shape[0] > max_poses:
        raise PlanRejected(f'waypoints: {pts.shape[0]} poses, more than planning.max_poses = '
                           f'{max_poses}; split the Path')
    bad = np.flatnonzero(~np.all(np.isfinite(pts), axis=1))
    if bad.size:
        raise PlanRejected(f'waypoints: poses[{bad[0]}] position must be finite, got '
                           f'{pts[bad[0]].tolist()}')
    out = [pts]
    for name, seq in (('times', times), ('yaws', yaws)):
        if seq is None:
            out.append(None)
            continue
        arr = np.asarray(seq, dtype=float)
        if arr.shape != (pts.shape[0],):
            raise PlanRejected(f'waypoints: {name} must have one entry per point '
                               f'({pts.shape[0]}), got shape {arr.shape}')
        if not np.all(np.isfinite(arr)):
            raise PlanRejected(f'waypoints: {name} must be finite')
        out.append(arr)
    return out


def _check_positions(pts: np.ndarray, limits: PlanLimits) -> None:
    with np.errstate(over='ignore'):          # 1e300 is far, not an error
        dist = np.linalg.norm(pts, axis=1)
    far = np.flatnonzero(dist > limits.max_distance_m)
    if far.size:
        i = int(far[0])
        raise PlanRejected(f'waypoints: poses[{i}] is {dist[i]:.4g} m from the origin, beyond '
                           f'planning.max_distance = {limits.max_distance_m:g} m')
    if limits.geofence is not None:
        out = np.flatnonzero(limits.geofence.outside(pts))
        if out.size:
            i = int(out[0])
            raise PlanRejected(f'waypoints: poses[{i}] is outside the geofence: '
                               f'{limits.geofence.why(pts[i])}')


def _merge(b0, pts, ts, ys, merge_m: float, at_rest: bool):
    """Near-duplicates → (kept indices, points, times, yaws, holds, notes); holds are
    positions in the kept list where the plan rests (timed near-duplicates). Near the
    start only a vehicle at rest merges: a moving one has to come back."""
    keep: list[int] = []
    holds: set[int] = set()
    notes: list[str] = []
    prev = np.asarray(b0, dtype=float)
    for i, p in enumerate(pts):
        d = float(np.linalg.norm(p - prev))
        if d >= merge_m or (not keep and not at_rest):
            keep.append(i)
            prev = p
            continue
        where = 'the start' if not keep else f'poses[{keep[-1]}]'
        if ts is None:
            if keep:
                notes.append(f'poses[{keep[-1]}] merged into poses[{i}] ({d:.3g} m apart, '
                             f'closer than planning.merge_distance = {merge_m:g} m)')
                keep[-1] = i
                prev = p
            else:
                notes.append(f'poses[{i}] dropped: {d:.3g} m from the start, closer than '
                             f'planning.merge_distance = {merge_m:g} m')
        else:
            keep.append(i)
            holds.add(len(keep) - 1)
            if len(keep) > 1:
                holds.add(len(keep) - 2)
            notes.append(f'poses[{i}] is {d:.3g} m from {where} (closer than '
                         f'planning.merge_distance = {merge_m:g} m): held there until '
                         f'{ts[i]:.3f} s')
    idx = np.array(keep, dtype=int)
    out_pts = pts[idx].copy()
    # a hold stays exactly where it began
    for h in sorted(holds):
        if h + 1 < len(keep) and (h + 1) in holds and \
                np.linalg.norm(out_pts[h + 1] - out_pts[h]) < merge_m:
            out_pts[h + 1] = out_pts[h]
    if len(keep) and at_rest and 0 in holds and np.linalg.norm(out_pts[0] - b0) < merge_m:
        out_pts[0] = b0
    return (idx, out_pts, None if ts is None else ts[idx], None if ys is None else ys[idx],
            holds, notes)


# ============================================================================ the check
def _windows(knots: np.ndarray, k: np.ndarray) -> np.ndarray:
    """(len(k), 4, 3) knots k−1 … k+2 around each segment k (clipped at the ends)."""
    n = knots.shape[0]
    idx = np.clip(k[:, None] + np.arange(-1, 3)[None, :], 0, n - 1)
    return knots[idx]


def _distinct(P: np.ndarray) -> np.ndarray:
    """P (m, 3) without points that repeat an earlier one (to round-off): fewer triangles
    and tetrahedra for :func:`hull_distance`."""
    scale = 1e-12 * (1.0 + float(np.max(np.abs(P))))
    keep = [0]
    for i in range(1, P.shape[0]):
        if np.min(np.max(np.abs(P[keep] - P[i]), axis=1)) > scale:
            keep.append(i)
    return P[keep]


def _excursions(traj: WaypointTrajectory, knots: np.ndarray, region: np.ndarray,
                segs: np.ndarray, skip_first: bool, bound: float, limits: PlanLimits):
    """For the segments ``segs``: (distance from the local hull + sampling margin, τ of
    the worst sample, the first sample outside the fence/sanity bound or None), each of
    length len(segs).

    Each segment is sampled so densely that the plan moves at most SAMPLE_MARGIN × bound
    between samples (its speed is at most the segment's maximum), and that distance is
    added. The distance to the polyline of the window (a subset of the hull) bounds the
    hull distance from above; only samples where that bound exceeds what the check
    allows get the exact computation.
    """
    T = traj.durations[segs]
    v = traj.segment_max_norms(1)[segs]
    n_s = np.clip(np.ceil(v * T / (2.0 * SAMPLE_MARGIN * bound)).astype(int) + 1,
                  _MIN_SAMPLES, _MAX_SAMPLES)
    local = np.repeat(np.arange(segs.size), n_s)        # which of segs
    seg = segs[local]
    first = np.concatenate([[0], np.cumsum(n_s)[:-1]])
    tau = (np.arange(seg.size) - np.repeat(first, n_s)) / np.repeat(n_s - 1, n_s)
    b = traj.sample_many(traj.times[seg] + tau * T[local])['b']
    margin = v * T / (2.0 * (n_s - 1))
    win = _windows(knots, seg)                            # (N, 4, 3)
    dist = np.minimum(np.minimum(segment_distance(b, win[:, 0], win[:, 1]),
                                 segment_distance(b, win[:, 1], win[:, 2])),
                      segment_distance(b, win[:, 2], win[:, 3]))
    exact = dist > bound - margin[local]
    near = seg <= 1   # windows that reach the start: the start region joins the hull
    far_x, near_x = exact & ~near, exact & near
    if np.any(far_x):
        dist[far_x] = hull_distance(b[far_x][:, None, :], win[far_x])[:, 0]
    for k in np.unique(seg[near_x]):          # segments 0 and 1: one point set each
        rows = near_x & (seg == k)
        dist[rows] = hull_distance(b[rows], _distinct(np.vstack([win[rows][0], region])))
    if skip_first:
        dist[seg == 0] = 0.0
    worst = np.full(segs.size, -1.0)
    np.maximum.at(worst, local, dist)
    order = np.lexsort((dist, local))         # the last of each segment is its worst
    last = np.concatenate([np.flatnonzero(np.diff(local[order])), [local.size - 1]])
    arg = np.zeros(segs.size, dtype=int)
    arg[local[order][last]] = order[last]
    exc = worst + margin
    if skip_first:
        exc[segs == 0] = 0.0
    outside = np.linalg.norm(b, axis=1) > limits.max_distance_m
    if limits.geofence is not None:
        outside |= limits.geofence.outside(b)
        if limits.geofence.outside(knots[0])[0]:
            # a vehicle outside the fence may get in: its way to the first waypoint is free
            outside &= seg >= (2 if skip_first else 1)
    fence = [None] * segs.size
    for i in np.flatnonzero(outside)[::-1]:
        fence[local[i]] = b[i]
    return exc, tau[arg], fence


# ============================================================================ the planner
def plan_waypoints(start: FlatOutput, points, times, yaws, limits: PlanLimits,
                   order: str = 'snap',
                   deadline: Callable[[], None] | None = None) -> Plan:
    """A plan from ``start`` (the reference state at the time the plan takes over,
    NED; ``start.t`` its time, s) through ``points`` (n, 3) NED, m.

    times : absolute arrival times (n,), s, or None (allocate from the limits).
    yaws : headings at the waypoints (n,), rad NED, or None (no heading in the plan).
        Unwrapped from ``start.yaw``: the shortest turn.
    deadline : called between the planner's steps; raises PlanRejected to abandon it.

    Raises PlanRejected naming the reason (module docstring for the rules).
    """
    check = deadline or (lambda: None)
    r = _ORDER_R.get(order)
    if r is None:
        raise PlanRejected(f"waypoints: order must be one of {sorted(_ORDER_R)}, got {order!r}")
    pts, ts, ys = _validated(points, times, yaws, limits.max_poses)
    _check_positions(pts, limits)
    b0 = np.asarray(start.b, dtype=float)
    t0 = float(start.t)
    if ts is not None:
        if ts[0] <= t0:
            raise PlanRejected(f'waypoints: first arrival time {ts[0]:.3f} s is not after the '
                               f'plan starts ({t0:.3f} s)')
        bad = np.flatnonzero(np.diff(ts) <= 0.0)
        if bad.size:
            i = int(bad[0]) + 1
            raise PlanRejected(f'waypoints: times must increase; poses[{i}] at {ts[i]:.3f} s '
                               f'is not after poses[{i - 1}] at {ts[i - 1]:.3f} s')
    d0 = np.array([start.v, start.a, start.j][:r - 1], dtype=float)
    with_yaw = ys is not None
    a_lim = limits.a_limit
    if not a_lim > 0.0:
        raise PlanRejected('waypoints: the vehicle has no thrust to spare for acceleration '
                           f'(a_vehicle = {limits.a_vehicle:g} m/s²)')
    speed0, accel0 = float(np.linalg.norm(d0[0])), float(np.linalg.norm(d0[1]))
    beyond = speed0 > limits.v_max or accel0 > a_lim
    braking = None
    if np.max(np.abs(d0)) > _AT_REST:
        braking = braking_manoeuvre(start, max(limits.v_max, speed0), max(a_lim, accel0),
                                    order, with_yaw)
        if braking.trajectory is None:      # it would stop within a micrometre: at rest
            braking = None
        elif braking.ratio > 1.0 + 1e-9:
            notes_start = [f'stopping from the current state needs {braking.ratio ** 2:.2f}x '
                           'the acceleration limit while braking']
    moving = braking is not None
    idx, wps, wts, wys, holds, notes = _merge(b0, pts, ts, ys, limits.merge_m, not moving)
    if moving and braking.ratio > 1.0 + 1e-9:
        notes = notes_start + notes
    if idx.size == 0:
        raise PlanRejected('waypoints: every waypoint is within planning.merge_distance = '
                           f'{limits.merge_m:g} m of where the plan starts')
    yaw_knots = None
    if with_yaw:
        yaw_knots = np.unwrap(np.concatenate([[start.yaw], wys]))
    yd0 = np.array([start.yaw_rate, start.yaw_acc, 0.0][:r - 1]) if with_yaw else None
    region = b0[None, :] if braking is None else braking.trajectory.sample_many(
        np.linspace(start.t, braking.trajectory.t_end, REGION_SAMPLES))['b']
    brake_len = 0.0 if braking is None else float(np.linalg.norm(braking.b_stop - b0))
    bound = excursion_bound(b0, pts)
    timed = wts is not None
    stops = set(holds)                    # positions in the kept list
    # a moving vehicle whose first waypoint is (nearly) where it is has to turn round:
    # no direct plan does that within the bound
    turn_round = moving and float(np.linalg.norm(wps[0] - b0)) < limits.merge_m
    braked = (beyond or turn_round) and not timed
    why_brake = ('the start state is beyond v_max/a_max' if beyond else
                 'the first waypoint is where the vehicle is' if turn_round else None)

    cache: dict = {}
    for _ in range(idx.size + 3):
        check()
        off = 2 if braked else 1
        knots = np.vstack([b0[None, :]] + ([braking.b_stop[None, :]] if braked else [])
                          + [wps])
        n = knots.shape[0]
        stop_knots = sorted({s + off for s in stops if s + off < n - 1} | ({1} if braked
                                                                          else set()))
        yk = None
        if with_yaw:
            yk = yaw_knots if not braked else np.concatenate(
                [[yaw_knots[0], braking.yaw_stop], yaw_knots[1:]])
        try:
            tk = _knot_times(knots, t0, wts, d0, r, order, stop_knots, braked, braking,
                             limits, a_lim)
        except ValueError as exc:
            if timed or braked:
                raise PlanRejected(f'waypoints: {exc}') from None
            braked, why_brake = True, 'no time scaling of a direct plan fits the limits'
            cache = {}
            continue
        try:
            traj = WaypointTrajectory(tk, knots, yaws=yk, order=order, start_derivs=d0,
                                      start_yaw_derivs=yd0, stops=stop_knots)
        except ValueError as exc:
            raise PlanRejected(f'waypoints: {exc}') from None
        if timed:
            _check_timed_limits(traj, limits, a_lim)
        check()
        exc, tau_w, fence = _checked(traj, knots, region, braked, bound, limits, stop_knots,
                                     cache)
        if braked and fence[0] is not None:
            raise PlanRejected('waypoints: from its current state the vehicle cannot stop '
                               'inside the geofence: ' + _fence_why(fence[0], limits))
        bad = [k for k in range(n - 1) if exc[k] > bound or fence[k] is not None]
        if not bad:
            plan_stops = tuple(sorted(int(idx[s]) for s in stops if s + off < n - 1))
            added_stops = sorted(set(plan_stops) - {int(idx[h]) for h in holds})
            if added_stops:
                notes.append('comes to rest at ' + ', '.join(f'poses[{i}]' for i in added_stops)
                             + f': flown through, the plan strays more than {bound:.3g} m '
                             'from its waypoints')
            if braked:
                notes.append(f'brakes to rest first ({brake_len:.2f} m, '
                             f'{braking.trajectory.t_end - t0:.2f} s): {why_brake}')
            return Plan(trajectory=traj, bound_m=bound,
                        excursion_m=float(max(0.0, np.max(exc))),
                        stops=plan_stops, braking=None if braking is None else
                        braking.trajectory, braked=braked, timed=timed,
                        notes=tuple(notes), waypoints=wps)
        added = False
        before = set(stops)
        for k in bad:
            first = k + (1 if tau_w[k] >= 0.5 else 0)
            for kn in (first, 2 * k + 1 - first):   # the nearer knot, then the other
                if off <= kn <= n - 2 and (kn - off) not in before:
                    if (kn - off) not in stops:      # (or a neighbour's stop covers it)
                        stops.add(kn - off)
                        added = True
                    break
            else:
                if k == 0 and not braked and not timed:
                    braked, why_brake = True, 'a direct turn from the current state strays ' \
                        f'{exc[0]:.3g} m (bound {bound:.3g} m)'
                    cache = {}
                    added = True
                elif fence[k] is not None:
                    raise PlanRejected('waypoints: the plan leaves the geofence: '
                                       + _fence_why(fence[k], limits))
                else:
                    raise PlanRejected(
                        f'waypoints: the plan strays {exc[k]:.3g} m from its waypoints near '
                        f'segment {k} (bound {bound:.3g} m)' + (
                            ' with the given times; send the Path without times to let '
                            'guidance allocate them' if timed else ''))
        if not added:   # pragma: no cover - every branch above adds or raises
            break
    raise PlanRejected('waypoints: no plan within the excursion bound was found')


def _checked(traj, knots, region, braked, bound, limits, stop_knots, cache):
    """:func:`_excursions` for every segment, reusing the results of pieces (between
    stops) that an earlier iteration checked: a piece is an independent optimum with its
    own time scale, so adding a stop elsewhere leaves it unchanged. ``cache`` maps a
    piece (first knot, last knot) to its results and is updated."""
    n = knots.shape[0]
    M = n - 1
    exc, tau, fence = np.zeros(M), np.zeros(M), [None] * M
    todo = []
    bounds = [0, *stop_knots, n - 1]
    pieces = list(zip(bounds[:-1], bounds[1:]))
    for i, j in pieces:
        got = cache.get((i, j))
        if got is None and j == i + 1 and (i > 0 or (not braked and traj.starts_at_rest)):
            # at rest at both ends of one segment: the chord itself, inside the hull; only
            # the fence is left to check (its ends are inside it, and it is convex)
            got = (np.zeros(1), np.zeros(1), (None,))
        if got is None:
            todo.extend(range(i, j))
        else:
            exc[i:j], tau[i:j], fence[i:j] = got[0], got[1], list(got[2])
    if todo:
        segs = np.array(todo)
        e, t, f = _excursions(traj, knots, region, segs, braked, bound, limits)
        exc[segs], tau[segs] = e, t
        for s_, f_ in zip(segs, f):
            fence[s_] = f_
    for i, j in pieces:
        cache[(i, j)] = (exc[i:j].copy(), tau[i:j].copy(), tuple(fence[i:j]))
    return exc, tau, fence


def _fence_why(b, limits: PlanLimits) -> str:
    if np.linalg.norm(b) > limits.max_distance_m:
        return (f'{np.linalg.norm(b):.4g} m from the origin, beyond planning.max_distance = '
                f'{limits.max_distance_m:g} m')
    return limits.geofence.why(b)


def _knot_times(knots, t0, wts, d0, r, order, stop_knots, braked, braking, limits, a_lim):
    """Knot times: the given ones, or allocated (braking first when ``braked``)."""
    if wts is not None:
        return np.concatenate([[t0], wts])
    if braked:
        t_b = braking.trajectory.t_end
        rest = allocate_times(knots[1:], limits.v_max, a_lim, t0=t_b, order=order,
                              stops=[k - 1 for k in stop_knots if k > 1],
                              floor_ratio=TIME_FLOOR_RATIO)
        return np.concatenate([[t0], rest])
    return allocate_times(knots, limits.v_max, a_lim, t0=t0, start_derivs=d0, order=order,
                          stops=stop_knots, floor_ratio=TIME_FLOOR_RATIO)


def _check_timed_limits(traj, limits: PlanLimits, a_lim: float) -> None:
    v, a = traj.max_speed_accel()
    if v > limits.v_max * LIMIT_SLACK:
        raise PlanRejected(f'waypoints: the timed plan needs {v:.2f} m/s, beyond '
                           f'v_max = {limits.v_max:g} m/s')
    if a > limits.a_max * LIMIT_SLACK:
        raise PlanRejected(f'waypoints: the timed plan needs {a:.2f} m/s², beyond '
                           f'a_max = {limits.a_max:g} m/s²')
    if a > a_lim * LIMIT_SLACK:
        raise PlanRejected(f'waypoints: the timed plan needs {a:.2f} m/s², beyond '
                           f'what the thrust allows ({a_lim:.2f} m/s²)')

