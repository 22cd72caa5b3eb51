"""Desired position trajectories b_d(t) for the guidance stage (paper §2.2, eq. 2–3).

The paper asks for a C² trajectory b_d(t) through waypoints b_d1 … b_dn at times
t_1 < … < t_n (eq. 2); the attitude stage then builds R_d, Ω_d from it (eq. 3, 17–21).
Analytic derivatives of R_d need the jerk and snap of b_d as well (NOTES.md item 9), so
every trajectory here returns b, v, a, j, s in closed form.

Frames and units
----------------
Core frame: NED inertial (e3 down), SI units. Positions in m, time in s. Heading ``yaw``
is in rad, measured in NED from north (x) toward east (y), so the desired first body axis
is b1d = [cos yaw, sin yaw, 0]. Yaw is returned *continuous* (unwrapped, not folded into
(−π, π]) so that yaw, yaw_rate and yaw_acc are consistent; use cos/sin of it.

Interface
---------
Every trajectory has ``t_start`` and ``t_end`` (s; analytic ones may have ``t_end = inf``),
``sample(t) -> FlatOutput`` and ``sample_many(ts) -> dict``. Outside [t_start, t_end] the
trajectory is clamped: the boundary position (and heading) is held with zero derivatives.
Waypoint trajectories end at rest, so the clamp after t_end is continuous.

Contents
--------
* :class:`WaypointTrajectory` — minimum-snap (degree 7, C⁶) or minimum-jerk (degree 5, C⁴)
  piecewise polynomials through the waypoints of eq. (2), the exact optimum solved as one
  banded linear system; optional heading spline; :func:`allocate_times` and
  :meth:`WaypointTrajectory.from_limits` pick the knot times from speed/acceleration limits.
* :class:`HelixTrajectory` (the paper's §6.2 reference), :class:`CircleTrajectory`,
  :class:`LemniscateTrajectory` (of Gerono), :class:`HoverTrajectory`.
* :func:`trajectory_from_config` — build any of these from a plain dict (YAML).
"""
from __future__ import annotations

import math
from bisect import bisect_right

import numpy as np
from numpy.polynomial import polynomial as npoly
from scipy.linalg import solve_banded

from .types import FlatOutput

__all__ = [
    'Trajectory', 'WaypointTrajectory', 'HelixTrajectory', 'CircleTrajectory',
    'LemniscateTrajectory', 'HoverTrajectory', 'allocate_times', 'trajectory_from_config',
    'PAPER_HELIX_RADIUS_X', 'PAPER_HELIX_RADIUS_Y', 'PAPER_HELIX_OMEGA',
    'PAPER_HELIX_CLIMB_RATE',
]

# --- the paper's §6.2 reference: b_d(t) = [0.4 sin(πt), 0.6 cos(πt), 0.4 t] -------------
PAPER_HELIX_RADIUS_X = 0.4  # m
PAPER_HELIX_RADIUS_Y = 0.6  # m
PAPER_HELIX_OMEGA = math.pi  # rad/s
PAPER_HELIX_CLIMB_RATE = 0.4  # m/s along +e3 (NED: this is downward)

# Number of derivatives a FlatOutput carries: b, v, a, j, s.
_N_FLAT = 5
# r = order of the derivative whose square integral is minimised; segments have degree 2r−1.
_ORDER_R = {'snap': 4, 'jerk': 3}
# Consecutive waypoints closer than this (m) are treated as duplicates.
_DUPLICATE_DISTANCE = 1e-9
# allocate_times: the sampled maxima may equal the limit up to this relative margin after
# the exact rescaling; durations are lengthened by it so the limits hold after round-off.
_ALLOC_SAFETY = 1e-9
# allocate_times with prescribed start derivatives (no exact scaling law): iterate until
# the binding limit ratio lies in [1 − tol, 1].
_ALLOC_TOL = 1e-3
_ALLOC_MAX_SCALE = 1e4
# segment_max_norms: grid points per segment, then bisection and Newton steps in each cell
# that holds a maximum.
_MAX_SEARCH_GRID = 65
_BISECTION_STEPS = 5
_NEWTON_STEPS = 3


# ============================================================================ validation
def _finite_scalar(name: str, value) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be a real number, got {value!r}') from None
    if not math.isfinite(x):
        raise ValueError(f'{name} must be finite, got {x}')
    return x


def _positive(name: str, value) -> float:
    x = _finite_scalar(name, value)
    if x <= 0.0:
        raise ValueError(f'{name} must be > 0, got {x}')
    return x


def _vector3(name: str, value) -> np.ndarray:
    try:
        x = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be a 3-vector of numbers, got {value!r}') from None
    if x.shape != (3,):
        raise ValueError(f'{name} must have shape (3,), got {x.shape}')
    if not np.all(np.isfinite(x)):
        raise ValueError(f'{name} must be finite, got {x.tolist()}')
    return x


def _array(name: str, value, ndim: int) -> np.ndarray:
    try:
        x = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be an array of numbers, got {value!r}') from None
    if x.ndim != ndim:
        raise ValueError(f'{name} must be {ndim}-D, got shape {x.shape}')
    bad = np.argwhere(~np.isfinite(x))
    if bad.size:
        idx = tuple(int(i) for i in bad[0])
        where = f'{name}[{idx[0]}]' if ndim == 1 else f'{name}[{idx[0]}][{idx[1]}]'
        raise ValueError(f'{where} must be finite, got {x[idx]}')
    return x


def _validate_points(points, held=None) -> np.ndarray:
    """(n, 3) waypoints in NED, m; ≥ 2, finite, no consecutive duplicates except across a
    held segment (``held[k]``: the trajectory is at rest at both of its knots, so it
    stays put; see ``stops``)."""
    pts = _array('points', points, 2)
    if pts.shape[1] != 3:
        raise ValueError(f'points must have shape (n, 3), got {pts.shape}')
    if pts.shape[0] < 2:
        raise ValueError(f'points must hold at least two waypoints, got {pts.shape[0]}')
    step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    dup_mask = step < _DUPLICATE_DISTANCE
    if held is not None:
        dup_mask &= ~held
    dup = np.flatnonzero(dup_mask)
    if dup.size:
        i = int(dup[0]) + 1
        raise ValueError(f'points[{i}] duplicates points[{i - 1}] '
                         f'(identical positions {pts[i].tolist()}); remove one of them')
    return pts


def _validate_times(times, n: int) -> np.ndarray:
    ts = _array('times', times, 1)
    if ts.shape[0] != n:
        raise ValueError(f'times must have one entry per waypoint ({n}), got {ts.shape[0]}')
    bad = np.flatnonzero(np.diff(ts) <= 0.0)
    if bad.size:
        i = int(bad[0]) + 1
        raise ValueError(f'times must be strictly increasing: times[{i}] = {ts[i]} '
                         f'is not greater than times[{i - 1}] = {ts[i - 1]}')
    return ts


def _validate_yaws(yaws, n: int) -> np.ndarray | None:
    if yaws is None:
        return None
    ys = _array('yaws', yaws, 1)
    if ys.shape[0] != n:
        raise ValueError(f'yaws must have one entry per waypoint ({n}), got {ys.shape[0]}')
    return np.unwrap(ys)


def _validate_stops(stops, n: int) -> tuple[int, ...]:
    """Sorted interior knot indices (1 … n−2) where the trajectory comes to rest."""
    try:
        out = sorted({int(k) for k in stops})
    except (TypeError, ValueError):
        raise ValueError(f'stops must be a sequence of knot indices, got {stops!r}') from None
    if out and (out[0] < 1 or out[-1] > n - 2):
        raise ValueError(f'stops must be interior knot indices 1 … {n - 2}, got {out}')
    return tuple(out)


def _at_rest(n: int, stops: tuple[int, ...], start_at_rest: bool) -> np.ndarray:
    """(n,) knots where the trajectory is at rest: the stops, the end, the start if so."""
    rest = np.zeros(n, dtype=bool)
    rest[list(stops)] = True
    rest[-1] = True
    rest[0] = start_at_rest
    return rest


def _validate_order(order) -> int:
    if order not in _ORDER_R:
        raise ValueError(f"order must be one of {sorted(_ORDER_R)}, got {order!r}")
    return _ORDER_R[order]


def _validate_start_derivs(name: str, value, r: int, width: int) -> np.ndarray:
    """Start derivatives 1 … r−1 as an (r−1, width) array; missing higher ones are zero."""
    out = np.zeros((r - 1, width))
    if value is None:
        return out
    try:
        x = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be a sequence of derivatives, got {value!r}') from None
    if width == 1 and x.ndim <= 1:
        x = x.reshape(-1, 1)
    if x.ndim != 2 or x.shape[1] != width:
        shape = '(k, 3) (v0, a0[, j0])' if width == 3 else '(k,) (yaw_rate0, yaw_acc0, …)'
        raise ValueError(f'{name} must have shape {shape}, got {x.shape}')
    if not 1 <= x.shape[0] <= r - 1:
        raise ValueError(f'{name}: this order prescribes 1 to {r - 1} start derivatives, '
                         f'got {x.shape[0]}')
    if not np.all(np.isfinite(x)):
        raise ValueError(f'{name} must be finite, got {x.tolist()}')
    out[:x.shape[0]] = x
    return out


# ====================================================================== common interface
def _hold(t: float, b: np.ndarray, yaw: float | None) -> FlatOutput:
    return FlatOutput(t=t, b=b.copy(), v=np.zeros(3), a=np.zeros(3), j=np.zeros(3),
                      s=np.zeros(3), yaw=yaw, yaw_rate=0.0, yaw_acc=0.0)


class Trajectory:
    """Common interface of every desired trajectory (NED, SI).

    Attributes
    ----------
    t_start, t_end : float, s. ``t_end`` may be ``inf`` for analytic trajectories.
    has_yaw : bool, whether samples carry a heading.

    Subclasses implement ``_sample_inside(t)`` (scalar, t_start ≤ t ≤ t_end) and
    ``_sample_many_inside(ts)`` (vectorised), and set ``_b_first``, ``_b_last``,
    ``_yaw_first``, ``_yaw_last`` (the held boundary values).
    """

    t_start: float
    t_end: float
    has_yaw: bool

    def sample(self, t: float) -> FlatOutput:
        """Desired b, v, a, j, s (NED; m, m/s, m/s², m/s³, m/s⁴) and heading at time t (s).

        Before ``t_start`` / after ``t_end`` the boundary position and heading are held
        with zero derivatives. Raises ValueError for a non-finite t.
        """
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f't must be finite, got {t}')
        if t < self.t_start:
            return _hold(t, self._b_first, self._yaw_first)
        if t > self.t_end:
            return _hold(t, self._b_last, self._yaw_last)
        return self._sample_inside(t)

    def sample_many(self, ts) -> dict:
        """Vectorised :meth:`sample` for plotting and ``planned_path``.

        Parameters
        ----------
        ts : (N,) times, s.

        Returns
        -------
        dict with 't' (N,), 'b', 'v', 'a', 'j', 's' (N, 3) in NED, SI; 'yaw' (N,) rad or
        ``None`` when the trajectory has no heading; 'yaw_rate', 'yaw_acc' (N,) (zeros
        without heading).
        """
        ts = _array('ts', np.atleast_1d(ts), 1)
        out = self._sample_many_inside(np.clip(ts, self.t_start, self.t_end))
        before = ts < self.t_start
        after = ts > self.t_end
        outside = before | after
        if np.any(outside):
            for key in ('v', 'a', 'j', 's'):
                out[key][outside] = 0.0
            out['b'][before] = self._b_first
            out['b'][after] = self._b_last
            out['yaw_rate'][outside] = 0.0
            out['yaw_acc'][outside] = 0.0
            if out['yaw'] is not None:
                out['yaw'][before] = self._yaw_first
                out['yaw'][after] = self._yaw_last
        out['t'] = ts
        return out

    def _sample_inside(self, t: float) -> FlatOutput:  # pragma: no cover - interface
        raise NotImplementedError

    def _sample_many_inside(self, ts: np.ndarray) -> dict:  # pragma: no cover
        raise NotImplementedError


# =================================================================== waypoint polynomials
def _falling(P: int) -> np.ndarray:
    """F[d, i] = i!/(i−d)! (d-th derivative of τ^i is F[d, i] τ^(i−d)), zero for i < d."""
    F = np.zeros((P, P))
    for d in range(P):
        for i in range(d, P):
            F[d, i] = math.perm(i, d)
    return F


def _solve_min_derivative(durations: np.ndarray, values: np.ndarray,
                          start_derivs: np.ndarray, r: int, stops=()) -> np.ndarray:
    """Exact minimum-∫|b^(r)|² piecewise polynomial through the knots, one banded solve.

    Each of the M segments is p_k(τ) = Σ_i c_{k,i} τ^i, τ = (t − t_k)/T_k ∈ [0, 1], of
    degree 2r − 1. Constraints (2rM in total, square): p_k(0) = x_k, p_k(1) = x_{k+1};
    derivatives 1 … r−1 prescribed at the two ends of the whole trajectory (start from
    ``start_derivs``, end zero); derivatives 1 … 2r−2 continuous at interior knots. This is
    the Euler–Lagrange optimum (C^{2r−2}); with only C^{r−1} imposed a QP reaches the same.
    At an interior knot listed in ``stops`` the trajectory comes to rest instead:
    derivatives 1 … r−1 are zero on both sides (the same number of rows, so the system
    stays square and banded), and the pieces on either side are independent optima.

    The rows are assembled with numpy index arithmetic, not per row in Python: for
    10⁴ segments the assembly was ~20× the cost of the banded solve itself.

    Parameters
    ----------
    durations : (M,) segment durations T_k, s.
    values : (M+1, C) knot values, one column per independent axis.
    start_derivs : (r−1, C) physical derivatives 1 … r−1 at the start.
    stops : interior knot indices (1 … M−1) where the trajectory is at rest.

    Returns
    -------
    (M, 2r, C) coefficients c_{k,i} in normalised time (units of ``values``).
    """
    M = durations.shape[0]
    P = 2 * r
    N = P * M
    C = values.shape[1]
    F = _falling(P)
    bw = 3 * r - 1  # lower = upper bandwidth of this row/column ordering
    W = P + 1       # widest row: a continuity row has P − d + 1 ≤ P entries
    cols = np.zeros((N, W), dtype=np.intp)
    vals = np.zeros((N, W))
    rhs = np.zeros((N, C))
    d_lo = np.arange(1, r)                      # derivative orders 1 … r−1
    i_all = np.arange(P)

    def put(rows, c, v):
        """Entries (rows[n], c[n, w]) = v[n, w]; unused slots have v = 0."""
        cols[rows, :c.shape[1]] = c
        vals[rows, :v.shape[1]] = v

    # start: position and derivatives 1 … r−1 at τ = 0 of segment 0
    put(np.array([0]), np.array([[0]]), np.array([[1.0]]))
    rhs[0] = values[0]
    put(d_lo, d_lo[:, None], F[d_lo, d_lo][:, None])
    rhs[d_lo] = start_derivs * (durations[0] ** d_lo)[:, None]
    # interior knots k = 1 … M−1: block of 2r rows starting at 2rk − r
    if M > 1:
        k = np.arange(1, M)
        base = P * k - r
        left, right = P * (k - 1), P * k
        put(base, left[:, None] + i_all, np.ones((M - 1, P)))
        rhs[base] = values[1:M]
        put(base + 1, right[:, None], np.ones((M - 1, 1)))
        rhs[base + 1] = values[1:M]
        # continuity of the physical d-th derivative, scaled by (T_{k−1} T_k)^{d/2}
        rho = np.sqrt(durations[1:] / durations[:-1])
        for d in range(1, 2 * r - 1):
            rows = base + 1 + d
            c = np.concatenate([left[:, None] + np.arange(d, P), (right + d)[:, None]], axis=1)
            v = np.concatenate([np.outer(rho ** d, F[d, d:]),
                                (-F[d, d] / rho ** d)[:, None]], axis=1)
            put(rows, c, v)
        stops = np.asarray(sorted(set(int(x) for x in stops)), dtype=np.intp)
        if stops.size:
            if stops.min() < 1 or stops.max() > M - 1:
                raise ValueError(f'stops must be interior knot indices 1 … {M - 1}, '
                                 f'got {stops.tolist()}')
            sb = P * stops - r
            cols[sb[:, None] + 2 + np.arange(2 * r - 2)] = 0
            vals[sb[:, None] + 2 + np.arange(2 * r - 2)] = 0.0
            sl, sr = P * (stops - 1), P * stops
            for d in range(1, r):
                put(sb + 1 + d, sl[:, None] + np.arange(d, P),
                    np.broadcast_to(F[d, d:], (stops.size, P - d)))
                put(sb + r + d, (sr + d)[:, None], np.full((stops.size, 1), F[d, d]))
    last = P * (M - 1)
    put(np.array([N - r]), last + i_all[None, :], np.ones((1, P)))
    rhs[N - r] = values[M]
    put(N - r + d_lo, last + np.array([np.arange(P)] * (r - 1)),
        np.array([F[d] for d in d_lo]))

    scale = 1.0 / np.max(np.abs(vals), axis=1)          # row equilibration
    rhs *= scale[:, None]
    rows = np.broadcast_to(np.arange(N)[:, None], cols.shape)
    used = vals != 0.0
    ab = np.zeros((2 * bw + 1, N))
    ab[bw + rows[used] - cols[used], cols[used]] = (vals * scale[:, None])[used]
    coef = solve_banded((bw, bw), ab, rhs, check_finite=False)
    return coef.reshape(M, P, C)


def _horner_tables(coef: np.ndarray, durations: np.ndarray) -> np.ndarray:
    """H[k, p, d, c]: coefficient of τ^p in the physical d-th time derivative, d < 5."""
    M, P, C = coef.shape
    F = _falling(P)
    H = np.zeros((M, P, _N_FLAT, C))
    for d in range(min(_N_FLAT, P)):
        inv_T_d = (1.0 / durations ** d)[:, None]
        for p in range(P - d):
            H[:, p, d, :] = coef[:, p + d, :] * F[d, p + d] * inv_T_d
    return H


class WaypointTrajectory(Trajectory):
    """Minimum-snap / minimum-jerk piecewise polynomial through waypoints, eq. (2).

    b_d(t_i) = b_di at t_1 < … < t_n exactly; each axis is solved independently (and the
    heading, if given, with the same machinery on the unwrapped yaws).

    * ``order='snap'``: degree-7 segments, minimum ∫|b⁽⁴⁾|² dt, C⁶ at interior knots.
    * ``order='jerk'``: degree-5 segments, minimum ∫|b⁽³⁾|² dt, C⁴ at interior knots.

    End conditions: derivatives 1 … r−1 (v, a, j for snap; v, a for jerk) are zero at the
    end; at the start they are zero or ``start_derivs`` — pass the current reference's
    (v, a, j) to replan smoothly from a running plan.

    Parameters
    ----------
    times : (n,) knot times t_i, s, strictly increasing.
    points : (n, 3) waypoints b_di, NED, m; no two consecutive identical.
    yaws : (n,) headings at the waypoints, rad (NED, from north toward east), or None.
        Unwrapped with ``np.unwrap`` before interpolation (the shortest turn between
        consecutive waypoints); heading derivatives are zero at both ends unless
        ``start_yaw_derivs`` is given.
    order : 'snap' or 'jerk'.
    start_derivs : (v0, a0[, j0]) start derivatives (m/s, m/s², m/s³), NED; missing
        higher ones are zero. At most r−1 entries (3 for snap, 2 for jerk).
    start_yaw_derivs : (yaw_rate0[, yaw_acc0[, yaw_jerk0]]) rad/s, rad/s², rad/s³.
    stops : interior knot indices (1 … n−2) where the trajectory comes to rest
        (derivatives 1 … r−1 zero, heading included): the pieces between stops are
        independent optima, and a piece that starts and ends at rest on one segment is a
        straight line between its knots. Two equal consecutive points are allowed when
        the trajectory rests at both (a hold).

    Raises
    ------
    ValueError naming the field and the reason, for any invalid input.
    """

    def __init__(self, times, points, yaws=None, order: str = 'snap', start_derivs=None,
                 start_yaw_derivs=None, stops=()):
        r = _validate_order(order)
        pts = _array('points', points, 2)
        n = pts.shape[0] if pts.ndim == 2 else 0
        stops = _validate_stops(stops, n) if n >= 2 else ()
        d0 = _validate_start_derivs('start_derivs', start_derivs, r, 3)
        rest = _at_rest(max(n, 1), stops, not np.any(d0))
        pts = _validate_points(pts, held=rest[:-1] & rest[1:] if n >= 2 else None)
        ts = _validate_times(times, n)
        ys = _validate_yaws(yaws, n)
        if ys is None and start_yaw_derivs is not None:
            raise ValueError('start_yaw_derivs given but yaws is None')
        yd0 = _validate_start_derivs('start_yaw_derivs', start_yaw_derivs, r, 1)
        self.stops = stops

        self.order = order
        self._r = r
        self._times = ts
        self._points = pts
        self._yaws = ys
        self._start_derivs = d0
        self.t_start = float(ts[0])
        self.t_end = float(ts[-1])
        self.has_yaw = ys is not None

        durations = np.diff(ts)
        values, starts = pts, d0
        if ys is not None:
            values = np.column_stack([pts, ys])
            starts = np.column_stack([d0, yd0])
        self._durations = durations
        self._coef = _solve_min_derivative(durations, values, starts, r, stops)
        self._H = _horner_tables(self._coef, durations)
        # hot-path tables: python lists, and per segment the Horner rows high → low power
        self._knots = [float(x) for x in ts]
        self._inv_T = [float(x) for x in 1.0 / durations]
        self._n_seg = durations.shape[0]
        self._horner = [tuple(self._H[k, p] for p in range(2 * r - 1, -1, -1))
                        for k in range(self._n_seg)]
        self._b_first = pts[0].copy()
        self._b_last = pts[-1].copy()
        self._yaw_first = None if ys is None else float(ys[0])
        self._yaw_last = None if ys is None else float(ys[-1])

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_limits(cls, points, v_max: float, a_max: float, t0: float = 0.0, yaws=None,
                    order: str = 'snap', start_derivs=None, start_yaw_derivs=None,
                    stops=()) -> 'WaypointTrajectory':
        """Trajectory through ``points`` starting at ``t0`` (s) with knot times from
        :func:`allocate_times`, so that max |v| ≤ v_max (m/s) and max |a| ≤ a_max (m/s²)."""
        times = allocate_times(points, v_max, a_max, t0=t0, start_derivs=start_derivs,
                               order=order, stops=stops)
        return cls(times, points, yaws=yaws, order=order, start_derivs=start_derivs,
                   start_yaw_derivs=start_yaw_derivs, stops=stops)

    # ---------------------------------------------------------------------- read-only
    @property
    def times(self) -> np.ndarray:
        """(n,) knot times, s."""
        return self._times.copy()

    @property
    def points(self) -> np.ndarray:
        """(n, 3) waypoints, NED, m."""
        return self._points.copy()

    @property
    def yaws(self) -> np.ndarray | None:
        """(n,) unwrapped waypoint headings, rad, or None."""
        return None if self._yaws is None else self._yaws.copy()

    @property
    def starts_at_rest(self) -> bool:
        """Whether the start derivatives are all zero."""
        return not np.any(self._start_derivs)

    @property
    def durations(self) -> np.ndarray:
        """(n−1,) segment durations, s."""
        return self._durations.copy()

    # ---------------------------------------------------------------------- evaluation
    def _segment(self, t: float) -> int:
        k = bisect_right(self._knots, t) - 1
        return min(max(k, 0), self._n_seg - 1)

    def _sample_inside(self, t: float) -> FlatOutput:
        k = self._segment(t)
        tau = (t - self._knots[k]) * self._inv_T[k]
        rows = self._horner[k]
        acc = rows[0] * tau
        for h in rows[1:-1]:
            acc += h
            acc *= tau
        acc += rows[-1]
        if self.has_yaw:
            return FlatOutput(t=t, b=acc[0, :3], v=acc[1, :3], a=acc[2, :3], j=acc[3, :3],
                              s=acc[4, :3], yaw=float(acc[0, 3]),
                              yaw_rate=float(acc[1, 3]), yaw_acc=float(acc[2, 3]))
        return FlatOutput(t=t, b=acc[0], v=acc[1], a=acc[2], j=acc[3], s=acc[4])

    def _sample_many_inside(self, ts: np.ndarray) -> dict:
        k = np.clip(np.searchsorted(self._times, ts, side='right') - 1, 0, self._n_seg - 1)
        tau = ((ts - self._times[k]) / self._durations[k])[:, None, None]
        H = self._H
        acc = H[k, -1] * tau
        for p in range(H.shape[1] - 2, 0, -1):
            acc += H[k, p]
            acc *= tau
        acc += H[k, 0]
        out = {key: acc[:, d, :3].copy() for d, key in enumerate(('b', 'v', 'a', 'j', 's'))}
        if self.has_yaw:
            out['yaw'] = acc[:, 0, 3].copy()
            out['yaw_rate'] = acc[:, 1, 3].copy()
            out['yaw_acc'] = acc[:, 2, 3].copy()
        else:
            out['yaw'] = None
            out['yaw_rate'] = np.zeros(ts.shape[0])
            out['yaw_acc'] = np.zeros(ts.shape[0])
        return out

    def derivative(self, t: float, n: int) -> np.ndarray:
        """n-th time derivative of b_d at t (NED, m/s^n), any n ≥ 0 (zero above the degree).

        Not the fast path; for analysis and tests (e.g. continuity of derivatives 5, 6).
        Clamped outside [t_start, t_end] like :meth:`sample`.
        """
        n = int(n)
        if n < 0:
            raise ValueError(f'n must be >= 0, got {n}')
        t = _finite_scalar('t', t)
        if t < self.t_start or t > self.t_end:
            if n:
                return np.zeros(3)
            return (self._b_first if t < self.t_start else self._b_last).copy()
        P = 2 * self._r
        if n >= P:
            return np.zeros(3)
        k = self._segment(t)
        tau = (t - self._knots[k]) * self._inv_T[k]
        c = self._coef[k, n:, :3] * _falling(P)[n, n:, None]
        return npoly.polyval(tau, c) * self._inv_T[k] ** n

    def max_speed_accel(self) -> tuple[float, float]:
        """(max |v_d|, max |a_d|) over [t_start, t_end], m/s and m/s².

        Exact up to round-off (see :meth:`segment_max_norms`).
        """
        return (float(np.max(self.segment_max_norms(1))),
                float(np.max(self.segment_max_norms(2))))

    def segment_max_norms(self, d: int) -> np.ndarray:
        """(M,) max over each segment of |b_d^(d)| (d = 1: speed, m/s; 2: acceleration,
        m/s²), exact up to round-off (:func:`_segment_max_norms`)."""
        return _segment_max_norms(self._H[:, :, d, :3])

    def __repr__(self) -> str:
        return (f'WaypointTrajectory(order={self.order!r}, n_points={self._points.shape[0]}, '
                f't=[{self.t_start:g}, {self.t_end:g}] s, yaw={self.has_yaw})')


def _segment_max_norms(c: np.ndarray) -> np.ndarray:
    """(M,) max over τ ∈ [0, 1] of |x_k(τ)|, x_k = Σ_p c[k, p] τ^p, c (M, P, 3).

    |x|² is a polynomial in τ on each segment. Its derivative is evaluated on a grid of
    ``_MAX_SEARCH_GRID`` points; every grid cell where it changes sign from + to − holds
    a maximum, bracketed by bisection and found by Newton steps to round-off. The result
    is exact unless two stationary points share one cell of width 1/64 (a polynomial of
    degree ≤ 12 cannot wiggle that fast at the scale of its own segment except by
    accident), and then the grid value is within (1/64)²·max|p''|/8 of it. All segments
    at once (numpy): no per-segment loop, no eigenvalue solve.
    """
    p = np.arange(c.shape[1])
    dc = c[:, 1:] * p[1:, None]                                # d/dτ

    def ev(coef, tau):
        """coef (K, Q, 3) at tau (K, G) → (K, G, 3), by Horner."""
        t = tau[..., None]
        acc = coef[:, None, -1] * t
        for q in range(coef.shape[1] - 2, 0, -1):
            acc += coef[:, None, q]
            acc *= t
        return acc + coef[:, None, 0]

    M = c.shape[0]
    grid = np.broadcast_to(np.linspace(0.0, 1.0, _MAX_SEARCH_GRID), (M, _MAX_SEARCH_GRID))
    x, dx = ev(c, grid), ev(dc, grid)
    best = np.einsum('kgi,kgi->kg', x, x).max(axis=1)
    slope = np.einsum('kgi,kgi->kg', x, dx)                    # ½ d|x|²/dτ
    k_idx, g_idx = np.nonzero((slope[:, :-1] > 0.0) & (slope[:, 1:] < 0.0))
    if k_idx.size:
        h = 1.0 / (_MAX_SEARCH_GRID - 1)
        lo, hi = g_idx * h, (g_idx + 1) * h
        ck, dck = c[k_idx], dc[k_idx]
        ddck = dck[:, 1:] * p[1:-1, None]
        for _ in range(_BISECTION_STEPS):
            mid = 0.5 * (lo + hi)
            m2 = mid[:, None]
            up = np.einsum('ni,ni->n', ev(ck, m2)[:, 0], ev(dck, m2)[:, 0]) > 0.0
            lo = np.where(up, mid, lo)
            hi = np.where(up, hi, mid)
        tau = 0.5 * (lo + hi)
        for _ in range(_NEWTON_STEPS):   # quadratic convergence from inside the bracket
            t2 = tau[:, None]
            xm, dxm, ddxm = ev(ck, t2)[:, 0], ev(dck, t2)[:, 0], ev(ddck, t2)[:, 0]
            g1 = np.einsum('ni,ni->n', xm, dxm)
            g2 = np.einsum('ni,ni->n', dxm, dxm) + np.einsum('ni,ni->n', xm, ddxm)
            with np.errstate(divide='ignore', invalid='ignore'):
                # (np.minimum/maximum: np.clip costs ~1 ms per call on small arrays here)
                tau = np.minimum(np.maximum(np.where(g2 < 0.0, tau - g1 / g2, tau), lo), hi)
        xm = ev(ck, tau[:, None])[:, 0]
        np.maximum.at(best, k_idx, np.einsum('ni,ni->n', xm, xm))
    return np.sqrt(np.maximum(best, 0.0))


def _trapezoid_duration(distance: np.ndarray, v_max: float, a_max: float) -> np.ndarray:
    """Rest-to-rest time over ``distance`` (m) with a trapezoidal (or triangular) speed
    profile bounded by v_max (m/s) and a_max (m/s²)."""
    cruise = distance >= v_max ** 2 / a_max
    return np.where(cruise, distance / v_max + v_max / a_max,
                    2.0 * np.sqrt(distance / a_max))


def profile_durations(points: np.ndarray, v_max: float, a_max: float,
                      v_start: float = 0.0) -> np.ndarray:
    """Segment times from a speed profile along the polyline through ``points`` (n, 3).

    The speed at each interior knot is capped by its corner: a circle tangent to both
    segments at half the shorter one has radius R = (d/2)·cot(θ/2) (θ the turning angle),
    and the cap is sqrt(a_max R) (no cap on a straight line, 0 for a reversal). A forward
    and a backward pass bound the knot speeds by what a_max allows over each segment
    (from ``v_start`` at the first knot, to rest at the last), and each segment's time is
    that of a trapezoidal profile between its knot speeds, at most v_max. Segments flown
    fast where the path is straight and slowly where it turns, with room to speed up from
    rest and to stop: the minimum-snap solve through these times stays close to the
    polyline, where rest-to-rest times per segment send it wide at the start and at
    corners (a 20-point circle: 0.24 m outside its chord polygon near the start against
    0.08 m along the rest; measured).
    """
    d = np.diff(points, axis=0)
    L = np.linalg.norm(d, axis=1)
    n = points.shape[0]
    cap = np.full(n, v_max)
    cap[0], cap[-1] = min(v_start, v_max), 0.0
    if n > 2:
        u = d / np.where(L > 0.0, L, 1.0)[:, None]
        cos_t = np.clip(np.einsum('ij,ij->i', u[:-1], u[1:]), -1.0, 1.0)
        half = 0.5 * np.arccos(cos_t)                    # θ/2
        with np.errstate(divide='ignore'):
            R = 0.5 * np.minimum(L[:-1], L[1:]) / np.tan(half)
        cap[1:-1] = np.minimum(v_max, np.sqrt(a_max * np.maximum(R, 0.0)))
    w = cap.copy()
    for k in range(n - 1):
        w[k + 1] = min(w[k + 1], math.sqrt(w[k] ** 2 + 2.0 * a_max * L[k]))
    for k in range(n - 2, -1, -1):
        w[k] = min(w[k], math.sqrt(w[k + 1] ** 2 + 2.0 * a_max * L[k]))
    v1, v2 = w[:-1], w[1:]
    vp = np.minimum(v_max, np.sqrt(np.maximum(a_max * L + 0.5 * (v1 ** 2 + v2 ** 2), 0.0)))
    vp = np.maximum(vp, np.maximum(v1, v2))
    ramp = (2.0 * vp ** 2 - v1 ** 2 - v2 ** 2) / (2.0 * a_max)   # distance speeding/slowing
    with np.errstate(divide='ignore', invalid='ignore'):
        T = (2.0 * vp - v1 - v2) / a_max + np.where(vp > 0.0, (L - ramp) / vp, 0.0)
    return np.maximum(T, 0.0)


def neighbour_floor(durations: np.ndarray, ratio: float) -> np.ndarray:
    """The smallest durations T'ₖ ≥ Tₖ with T'ₖ ≥ ratio·max(T'ₖ₋₁, T'ₖ₊₁), i.e.
    T'ₖ = maxⱼ Tⱼ ratio^|k−j| (two sweeps of a running maximum in log space).

    The time floor of :func:`allocate_times`: without it a short segment between long
    ones gets a near-zero time, the minimum-snap solve crosses it at the speed of its
    neighbours and swings far outside the waypoints (issue 13: 1 µm between two
    waypoints of a 1 m move gave a 14 m excursion).
    """
    T = np.asarray(durations, dtype=float)
    if T.size < 2 or ratio <= 0.0:
        return T.copy()
    lr = math.log(ratio)
    k = np.arange(T.size)
    logT = np.log(T)
    fwd = np.maximum.accumulate(logT - k * lr) + k * lr             # max_{j ≤ k}
    bwd = (np.maximum.accumulate((logT + k * lr)[::-1]))[::-1] - k * lr  # max_{j ≥ k}
    # exp(log T) can come back an ulp below T: the floor never shortens a duration
    return np.maximum(np.exp(np.maximum(fwd, bwd)), T)


def _parts(n: int, stops: tuple[int, ...]) -> list[tuple[int, int]]:
    """Knot ranges [i, j] between consecutive rest knots: 0, the stops, n − 1."""
    bounds = [0, *stops, n - 1]
    return list(zip(bounds[:-1], bounds[1:]))


def allocate_times(points, v_max: float, a_max: float, t0: float = 0.0, start_derivs=None,
                   order: str = 'snap', stops=(), floor_ratio: float = 0.5) -> np.ndarray:
    """Knot times for :class:`WaypointTrajectory` from speed and acceleration limits.

    Initial segment durations come from a speed profile along the polyline
    (:func:`profile_durations`: corner speeds, speeding up from the start state's speed
    and slowing to rest at each stop), raised by the time floor :func:`neighbour_floor`
    (no segment gets less than ``floor_ratio`` of a neighbour's time). Each piece between ``stops`` is an
    independent optimum, so its durations are scaled by their own factor k: time scaling
    by k scales v by 1/k and a by 1/k², so with zero start derivatives
    k = max(max|v|/v_max, sqrt(max|a|/a_max)) makes the binding limit exactly active
    (k may be < 1 when the guess is conservative). With ``start_derivs`` the start state
    of the first piece does not scale, so its k is searched (the smallest k that fits, on
    a log grid, refined until the binding ratio lies in [1 − 1e-3, 1]). The search
    reuses one solve: the coefficients in normalised time are X + Σ_d k^d Y_d (the
    matrix depends on duration ratios only), and only the first segments, where the Y_d
    are not negligible, are re-examined for each k, all candidate k at once.

    Parameters
    ----------
    points : (n, 3) waypoints, NED, m.
    v_max : speed limit (Euclidean norm), m/s, > 0.
    a_max : acceleration limit (Euclidean norm), m/s², > 0.
    t0 : time of the first waypoint, s.
    start_derivs : (v0, a0[, j0]) as in :class:`WaypointTrajectory`; |v0| ≤ v_max and
        |a0| ≤ a_max are required.
    order : 'snap' or 'jerk'.
    stops : interior knots where the trajectory comes to rest (:class:`WaypointTrajectory`).
    floor_ratio : the time floor's ratio, in [0, 1).

    Returns
    -------
    (n,) strictly increasing knot times, s, starting at t0.

    Raises
    ------
    ValueError naming the field; 'start_derivs: no time scaling ...' when no k ≤ 1e4
    keeps the first piece within the limits from that start state.
    """
    r = _validate_order(order)
    d0 = _validate_start_derivs('start_derivs', start_derivs, r, 3)
    pts = _array('points', points, 2)
    stops = _validate_stops(stops, pts.shape[0]) if pts.ndim == 2 else ()
    rest = _at_rest(max(pts.shape[0], 1), stops, not np.any(d0))
    pts = _validate_points(pts, held=rest[:-1] & rest[1:])
    v_max = _positive('v_max', v_max)
    a_max = _positive('a_max', a_max)
    t0 = _finite_scalar('t0', t0)
    v0, a0 = np.linalg.norm(d0[0]), np.linalg.norm(d0[1])
    if v0 > v_max:
        raise ValueError(f'start_derivs: start speed {v0:g} m/s exceeds v_max = {v_max:g}')
    if a0 > a_max:
        raise ValueError(f'start_derivs: start acceleration {a0:g} m/s² exceeds '
                         f'a_max = {a_max:g}')
    length = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    parts = _parts(pts.shape[0], stops)
    base = np.ones(length.shape[0])      # a hold (a piece that does not move) keeps 1 s
    v_start = 0.0
    if np.any(d0) and length[0] > 0.0:  # the start speed along the first segment
        v_start = max(0.0, float(np.dot(d0[0], pts[1] - pts[0]) / length[0]))
    for p, (i, j) in enumerate(parts):
        seg = length[i:j]
        if np.any(seg > 0.0):
            prof = profile_durations(pts[i:j + 1], v_max, a_max, v_start if p == 0 else 0.0)
            base[i:j] = neighbour_floor(np.maximum(prof, _DUPLICATE_DISTANCE * prof.max()),
                                        floor_ratio)
    durations = base.copy()
    first = 0
    if np.any(d0):   # the first piece keeps the start state: its own iterative scale
        j0 = parts[0][1]
        durations[:j0] *= _scale_with_start(base[:j0], pts[:j0 + 1], d0, r, v_max, a_max)
        first = 1
    if first < len(parts):
        # every other piece starts at rest: one solve for all of them (the stops make them
        # independent), one scale factor each from its own maxima
        k0 = parts[first][0]
        sub_stops = [k - k0 for k in stops if k > k0]
        H = _horner_tables(_solve_min_derivative(base[k0:], pts[k0:], np.zeros((r - 1, 3)), r,
                                                 sub_stops), base[k0:])
        v = _segment_max_norms(H[:, :, 1, :3])
        a = _segment_max_norms(H[:, :, 2, :3])
        starts = np.array([i - k0 for i, _ in parts[first:]])
        k = np.maximum(np.maximum.reduceat(v, starts) / v_max,
                       np.sqrt(np.maximum.reduceat(a, starts) / a_max)) * (1.0 + _ALLOC_SAFETY)
        k[k == 0.0] = 1.0
        for (i, j), kp in zip(parts[first:], k):
            durations[i:j] *= kp
    return t0 + np.concatenate([[0.0], np.cumsum(durations)])


def _scale_with_start(base: np.ndarray, pts: np.ndarray, d0: np.ndarray, r: int,
                      v_max: float, a_max: float) -> float:
    """The time scale k of a piece with prescribed start derivatives (allocate_times)."""
    M = base.shape[0]
    C = 3 * r   # columns: positions, then one block of 3 per start derivative
    values = np.zeros((M + 1, C))
    values[:, :3] = pts
    starts = np.zeros((r - 1, C))
    for d in range(1, r):
        starts[d - 1, 3 * d:3 * d + 3] = d0[d - 1]
    sol = _solve_min_derivative(base, values, starts, r)          # (M, P, C) at k = 1
    X = sol[:, :, :3]
    Y = [sol[:, :, 3 * d:3 * d + 3] for d in range(1, r)]
    # segments where the start state still matters; beyond them the coefficients are X's
    # and the maxima scale exactly as k^-1 (speed) and k^-2 (acceleration)
    scale = np.max(np.abs(X)) + 1e-300
    reach = np.max(np.abs(np.stack(Y)), axis=(0, 2, 3))
    near = np.flatnonzero(reach > 1e-13 * scale)
    n_near = int(near[-1]) + 1 if near.size else 1
    HX = _horner_tables(X, base)
    vX, aX = _segment_max_norms(HX[:, :, 1, :3]), _segment_max_norms(HX[:, :, 2, :3])
    far_v = float(np.max(vX[n_near:], initial=0.0))
    far_a = float(np.max(aX[n_near:], initial=0.0))

    P = X.shape[1]

    def ratios(ks: np.ndarray) -> np.ndarray:
        """max(v/v_max, sqrt(a/a_max)) at each scale in ks (K,): one vectorised pass."""
        coef = X[None, :n_near] + sum(ks[:, None, None, None] ** d * Y[d - 1][None, :n_near]
                                      for d in range(1, r))
        K = ks.shape[0]
        H = _horner_tables(coef.reshape(K * n_near, P, 3),
                           (ks[:, None] * base[None, :n_near]).reshape(-1))
        v = _segment_max_norms(H[:, :, 1, :3]).reshape(K, n_near).max(axis=1)
        a = _segment_max_norms(H[:, :, 2, :3]).reshape(K, n_near).max(axis=1)
        v = np.maximum(v, far_v / ks)
        a = np.maximum(a, far_a / ks ** 2)
        return np.maximum(v / v_max, np.sqrt(a / a_max))

    # the smallest scale that fits, on a log grid from well below the scale the plan
    # would need from rest up to _ALLOC_MAX_SCALE, then refined in rounds of 9 points
    k0 = max(float(vX.max()) / v_max, math.sqrt(float(aX.max()) / a_max), 1e-3)
    ks = np.geomspace(k0 / 8.0, max(_ALLOC_MAX_SCALE, 16.0 * k0), 33)
    g = ratios(ks)
    fit = np.flatnonzero(g <= 1.0)
    if not fit.size:
        raise ValueError('start_derivs: no time scaling keeps the trajectory within '
                         f'v_max = {v_max:g} m/s and a_max = {a_max:g} m/s² from this '
                         'start state')
    i = int(fit[0])
    if i == 0:
        return float(ks[0])
    lo, hi, g_hi = ks[i - 1], ks[i], g[i]
    while g_hi < 1.0 - _ALLOC_TOL and hi / lo > 1.0 + 1e-9:
        grid = np.geomspace(lo, hi, 9)
        gg = ratios(grid[1:-1])
        inner = np.flatnonzero(gg <= 1.0)
        j = int(inner[0]) + 1 if inner.size else 8
        lo, hi = grid[j - 1], grid[j]
        g_hi = gg[j - 1] if j < 8 else g_hi
    return float(hi)


# ================================================================ analytic trajectories
class _AnalyticTrajectory(Trajectory):
    """Closed-form trajectory b_d(τ), τ = t − t_start, on [t_start, t_end]."""

    def __init__(self, yaw, t_start, t_end):
        self.t_start = _finite_scalar('t_start', t_start)
        t_end = float(t_end)
        if math.isnan(t_end) or t_end <= self.t_start:
            raise ValueError(f't_end must be > t_start = {self.t_start}, got {t_end}')
        self.t_end = t_end
        self._yaw_const = None if yaw is None else _finite_scalar('yaw', yaw)

    def _finish_init(self):
        first = self._sample_inside(self.t_start)
        self._b_first, self._yaw_first = first.b.copy(), first.yaw
        if math.isfinite(self.t_end):
            last = self._sample_inside(self.t_end)
            self._b_last, self._yaw_last = last.b.copy(), last.yaw
        else:
            self._b_last, self._yaw_last = self._b_first, self._yaw_first  # never used
        self.has_yaw = first.yaw is not None

    def _many(self, ts, b, v, a, j, s, yaw=None, yaw_rate=None, yaw_acc=None) -> dict:
        n = ts.shape[0]
        if yaw is None and self._yaw_const is not None:
            yaw = np.full(n, self._yaw_const)
        return {'b': b, 'v': v, 'a': a, 'j': j, 's': s, 'yaw': yaw,
                'yaw_rate': np.zeros(n) if yaw_rate is None else yaw_rate,
                'yaw_acc': np.zeros(n) if yaw_acc is None else yaw_acc}


class HelixTrajectory(_AnalyticTrajectory):
    """Elliptic helix of the paper's simulation, §6.2, in the core (NED) frame.

    b_d(τ) = center + [r_x sin(ωτ), r_y cos(ωτ), c τ],  τ = t − t_start,

    with exact derivatives. The defaults (r_x = 0.4 m, r_y = 0.6 m, ω = π rad/s,
    c = 0.4 m/s, center 0, t_start 0) give exactly the paper's
    b_d(t) = [0.4 sin(πt), 0.6 cos(πt), 0.4 t]. Note that with e3 down (NED) a positive
    ``climb_rate`` moves along +e3, i.e. *downward*; pass a negative value to climb.

    Parameters
    ----------
    radius_x, radius_y : semi-axes along north and east, m.
    omega : angular rate, rad/s.
    climb_rate : rate along +e3 (down), m/s.
    yaw : constant heading, rad, or None (no heading).
    center : (3,) offset of the axis, NED, m.
    t_start, t_end : s; t_end may be inf.
    """

    def __init__(self, radius_x: float = PAPER_HELIX_RADIUS_X,
                 radius_y: float = PAPER_HELIX_RADIUS_Y, omega: float = PAPER_HELIX_OMEGA,
                 climb_rate: float = PAPER_HELIX_CLIMB_RATE, yaw: float | None = None,
                 center=(0.0, 0.0, 0.0), t_start: float = 0.0, t_end: float = math.inf):
        super().__init__(yaw, t_start, t_end)
        self.radius_x = _finite_scalar('radius_x', radius_x)
        self.radius_y = _finite_scalar('radius_y', radius_y)
        self.omega = _finite_scalar('omega', omega)
        self.climb_rate = _finite_scalar('climb_rate', climb_rate)
        self.center = _vector3('center', center)
        self._finish_init()

    def sample_floats(self, t: float) -> tuple:
        """The sample at t in [t_start, t_end] as 18 Python floats: b, v, a, j, s (3 each,
        NED), then yaw (None when the helix has no heading), yaw rate, yaw acceleration.
        (The fast control step reads the reference as floats.)"""
        tau = t - self.t_start
        w = self.omega
        sn, cs = math.sin(w * tau), math.cos(w * tau)
        rx, ry = self.radius_x, self.radius_y
        c0, c1, c2 = self.center.tolist()
        w2 = w * w
        w3 = w2 * w
        w4 = w2 * w2
        climb = self.climb_rate
        return (c0 + rx * sn, c1 + ry * cs, c2 + climb * tau,
                rx * w * cs, -ry * w * sn, climb,
                -rx * w2 * sn, -ry * w2 * cs, 0.0,
                -rx * w3 * cs, ry * w3 * sn, 0.0,
                rx * w4 * sn, ry * w4 * cs, 0.0,
                self._yaw_const, 0.0, 0.0)

    def _sample_inside(self, t: float) -> FlatOutput:
        f = self.sample_floats(t)
        return FlatOutput(t=t, b=np.array(f[0:3]), v=np.array(f[3:6]), a=np.array(f[6:9]),
                          j=np.array(f[9:12]), s=np.array(f[12:15]), yaw=f[15])

    def _sample_many_inside(self, ts: np.ndarray) -> dict:
        tau = ts - self.t_start
        w = self.omega
        sn, cs = np.sin(w * tau), np.cos(w * tau)
        rx, ry = self.radius_x, self.radius_y
        z = np.zeros_like(tau)
        b = np.column_stack([rx * sn, ry * cs, self.climb_rate * tau]) + self.center
        v = np.column_stack([rx * w * cs, -ry * w * sn, np.full_like(tau, self.climb_rate)])
        a = np.column_stack([-rx * w ** 2 * sn, -ry * w ** 2 * cs, z])
        j = np.column_stack([-rx * w ** 3 * cs, ry * w ** 3 * sn, z])
        s = np.column_stack([rx * w ** 4 * sn, ry * w ** 4 * cs, z])
        return self._many(ts, b, v, a, j, s)


_YAW_MODES = ('none', 'constant', 'tangent')


class CircleTrajectory(_AnalyticTrajectory):
    """Horizontal circle at constant rate, NED.

    b_d(τ) = center + radius [cos θ, sin θ, 0],  θ = ω τ + phase,  τ = t − t_start.

    ω > 0 turns clockwise seen from above (north → east, the NED positive yaw sense).

    Parameters
    ----------
    center : (3,) NED, m.  radius : m, > 0.  omega : rad/s.  phase : rad.
    yaw_mode : 'none' (no heading), 'constant' (``yaw``, rad) or 'tangent' (heading along
        the velocity: yaw = θ + sign(ω) π/2, yaw_rate = ω, continuous; needs ω ≠ 0).
    t_start, t_end : s; t_end may be inf.
    """

    def __init__(self, center, radius: float, omega: float, yaw_mode: str = 'none',
                 yaw: float | None = None, phase: float = 0.0, t_start: float = 0.0,
                 t_end: float = math.inf):
        if yaw_mode not in _YAW_MODES:
            raise ValueError(f'yaw_mode must be one of {list(_YAW_MODES)}, got {yaw_mode!r}')
        if yaw_mode == 'constant' and yaw is None:
            raise ValueError("yaw is required when yaw_mode is 'constant'")
        if yaw_mode != 'constant' and yaw is not None:
            raise ValueError(f"yaw is only used with yaw_mode 'constant', got yaw_mode "
                             f'{yaw_mode!r}')
        super().__init__(yaw, t_start, t_end)
        self.center = _vector3('center', center)
        self.radius = _positive('radius', radius)
        self.omega = _finite_scalar('omega', omega)
        self.phase = _finite_scalar('phase', phase)
        if yaw_mode == 'tangent' and self.omega == 0.0:
            raise ValueError("omega must be nonzero when yaw_mode is 'tangent'")
        self.yaw_mode = yaw_mode
        self._tangent_offset = math.copysign(math.pi / 2.0, self.omega)
        self._finish_init()

    def _sample_inside(self, t: float) -> FlatOutput:
        w = self.omega
        th = w * (t - self.t_start) + self.phase
        cs, sn = math.cos(th), math.sin(th)
        r = self.radius
        rw = r * w
        rw2 = rw * w
        rw3 = rw2 * w
        rw4 = rw3 * w
        c0, c1, c2 = self.center
        if self.yaw_mode == 'tangent':
            yaw, yaw_rate = th + self._tangent_offset, w
        else:
            yaw, yaw_rate = self._yaw_const, 0.0
        return FlatOutput(
            t=t,
            b=np.array([c0 + r * cs, c1 + r * sn, c2]),
            v=np.array([-rw * sn, rw * cs, 0.0]),
            a=np.array([-rw2 * cs, -rw2 * sn, 0.0]),
            j=np.array([rw3 * sn, -rw3 * cs, 0.0]),
            s=np.array([rw4 * cs, rw4 * sn, 0.0]),
            yaw=yaw, yaw_rate=yaw_rate)

    def _sample_many_inside(self, ts: np.ndarray) -> dict:
        w = self.omega
        th = w * (ts - self.t_start) + self.phase
        cs, sn = np.cos(th), np.sin(th)
        r = self.radius
        z = np.zeros_like(th)
        b = np.column_stack([r * cs, r * sn, z]) + self.center
        v = np.column_stack([-r * w * sn, r * w * cs, z])
        a = np.column_stack([-r * w ** 2 * cs, -r * w ** 2 * sn, z])
        j = np.column_stack([r * w ** 3 * sn, -r * w ** 3 * cs, z])
        s = np.column_stack([r * w ** 4 * cs, r * w ** 4 * sn, z])
        if self.yaw_mode == 'tangent':
            return self._many(ts, b, v, a, j, s, yaw=th + self._tangent_offset,
                              yaw_rate=np.full_like(th, w))
        return self._many(ts, b, v, a, j, s)


class LemniscateTrajectory(_AnalyticTrajectory):
    """Horizontal figure-eight: the lemniscate of **Gerono**, NED.

    b_d(τ) = center + [a sin(ωτ), (a/2) sin(2ωτ), 0],  τ = t − t_start,

    i.e. y = x √(1 − x²/a²)·sign, width 2a along north, a/2 wide along east, period 2π/ω.
    Gerono (not Bernoulli) because its time law is a pair of sinusoids: smooth, exact
    derivatives of every order, no speed singularity at the crossing. It starts at the
    centre moving with velocity a ω [1, 1, 0].

    Parameters
    ----------
    center : (3,) NED, m.  a : half-width, m, > 0.  omega : rad/s.
    yaw : constant heading, rad, or None.  t_start, t_end : s.
    """

    def __init__(self, center, a: float, omega: float, yaw: float | None = None,
                 t_start: float = 0.0, t_end: float = math.inf):
        super().__init__(yaw, t_start, t_end)
        self.center = _vector3('center', center)
        self.a = _positive('a', a)
        self.omega = _finite_scalar('omega', omega)
        self._finish_init()

    def _sample_inside(self, t: float) -> FlatOutput:
        w = self.omega
        th = w * (t - self.t_start)
        s1, c1 = math.sin(th), math.cos(th)
        s2, c2 = math.sin(2.0 * th), math.cos(2.0 * th)
        ax, ay = self.a, 0.5 * self.a
        w2 = 2.0 * w  # rate of the second harmonic
        p0, p1, p2 = self.center
        return FlatOutput(
            t=t,
            b=np.array([p0 + ax * s1, p1 + ay * s2, p2]),
            v=np.array([ax * w * c1, ay * w2 * c2, 0.0]),
            a=np.array([-ax * w ** 2 * s1, -ay * w2 ** 2 * s2, 0.0]),
            j=np.array([-ax * w ** 3 * c1, -ay * w2 ** 3 * c2, 0.0]),
            s=np.array([ax * w ** 4 * s1, ay * w2 ** 4 * s2, 0.0]),
            yaw=self._yaw_const)

    def _sample_many_inside(self, ts: np.ndarray) -> dict:
        w = self.omega
        th = w * (ts - self.t_start)
        s1, c1 = np.sin(th), np.cos(th)
        s2, c2 = np.sin(2.0 * th), np.cos(2.0 * th)
        ax, ay = self.a, 0.5 * self.a
        w2 = 2.0 * w
        z = np.zeros_like(th)
        b = np.column_stack([ax * s1, ay * s2, z]) + self.center
        v = np.column_stack([ax * w * c1, ay * w2 * c2, z])
        a = np.column_stack([-ax * w ** 2 * s1, -ay * w2 ** 2 * s2, z])
        j = np.column_stack([-ax * w ** 3 * c1, -ay * w2 ** 3 * c2, z])
        s = np.column_stack([ax * w ** 4 * s1, ay * w2 ** 4 * s2, z])
        return self._many(ts, b, v, a, j, s)


class HoverTrajectory(_AnalyticTrajectory):
    """Hold ``point`` (3,) NED, m, with optional constant heading ``yaw`` (rad)."""

    def __init__(self, point, yaw: float | None = None, t_start: float = 0.0,
                 t_end: float = math.inf):
        super().__init__(yaw, t_start, t_end)
        self.point = _vector3('point', point)
        self._finish_init()

    def _sample_inside(self, t: float) -> FlatOutput:
        return _hold(t, self.point, self._yaw_const)

    def _sample_many_inside(self, ts: np.ndarray) -> dict:
        n = ts.shape[0]
        z = np.zeros((n, 3))
        return self._many(ts, np.tile(self.point, (n, 1)), z, z.copy(), z.copy(), z.copy())


# ================================================================================ factory
_WAYPOINT_KEYS = ('points', 'times', 'v_max', 'a_max', 'yaws', 'order', 't0',
                  'start_derivs', 'start_yaw_derivs')
#: closed-form trajectories (their time origin is ``t_start``)
ANALYTIC_TYPES = frozenset({'helix', 'circle', 'lemniscate', 'hover'})

_FACTORIES = {
    'helix': (HelixTrajectory, ('radius_x', 'radius_y', 'omega', 'climb_rate', 'yaw',
                                'center', 't_start', 't_end')),
    'circle': (CircleTrajectory, ('center', 'radius', 'omega', 'yaw_mode', 'yaw', 'phase',
                                  't_start', 't_end')),
    'lemniscate': (LemniscateTrajectory, ('center', 'a', 'omega', 'yaw', 't_start',
                                          't_end')),
    'hover': (HoverTrajectory, ('point', 'yaw', 't_start', 't_end')),
    'waypoints': (None, _WAYPOINT_KEYS),
}


class ShiftedTrajectory(Trajectory):
    """Another trajectory moved by a constant ``offset`` (NED, m): b_d(t) + offset, the
    derivatives and the heading unchanged — a fleet vehicle's copy of the scenario's plan
    (guidance ``trajectory.offset_ned``). Anything else is the inner trajectory's."""

    def __init__(self, inner: Trajectory, offset):
        self.inner = inner
        self.offset = _array('offset', offset, 1).copy()
        if self.offset.shape != (3,) or not np.all(np.isfinite(self.offset)):
            raise ValueError(f'offset must be 3 finite numbers, got {offset!r}')
        self.t_start, self.t_end, self.has_yaw = inner.t_start, inner.t_end, inner.has_yaw
        self._b_first = np.asarray(inner._b_first, float) + self.offset
        self._b_last = np.asarray(inner._b_last, float) + self.offset
        self._yaw_first, self._yaw_last = inner._yaw_first, inner._yaw_last

    def __getattr__(self, name):   # only for what this class does not define
        return getattr(self.__dict__['inner'], name)

    def _sample_inside(self, t: float) -> FlatOutput:
        f = self.inner._sample_inside(t)
        return FlatOutput(t=f.t, b=f.b + self.offset, v=f.v, a=f.a, j=f.j, s=f.s,
                          yaw=f.yaw, yaw_rate=f.yaw_rate, yaw_acc=f.yaw_acc)

    def _sample_many_inside(self, ts: np.ndarray) -> dict:
        out = self.inner._sample_many_inside(ts)
        out['b'] = out['b'] + self.offset
        return out

    def __repr__(self) -> str:
        return f'ShiftedTrajectory({self.inner!r}, offset={self.offset.tolist()})'


def trajectory_from_config(cfg: dict) -> Trajectory:
    """Build a trajectory from a plain dict (e.g. a YAML block).

    ``cfg['type']`` is one of 'helix', 'circle', 'lemniscate', 'hover', 'waypoints'; the
    other keys are the constructor's keyword arguments. For 'waypoints': 'points' (n×3)
    and either 'times' (n) or both 'v_max' and 'a_max' (then :meth:`from_limits`, optional
    't0'); optional 'yaws', 'order', 'start_derivs', 'start_yaw_derivs'.

    Example: ``{'type': 'helix'}`` is the paper's §6.2 reference. Any type takes an
    optional 'offset' (3 numbers, NED): the trajectory moved by it
    (:class:`ShiftedTrajectory`).

    Raises ValueError naming an unknown type, unknown or missing keys, or bad values.
    """
    if not isinstance(cfg, dict):
        raise ValueError(f'trajectory config must be a dict, got {type(cfg).__name__}')
    if 'offset' in cfg:
        cfg = dict(cfg)
        offset = cfg.pop('offset')
        return ShiftedTrajectory(trajectory_from_config(cfg), offset)
    if 'type' not in cfg:
        raise ValueError(f"trajectory config needs a 'type' (one of {sorted(_FACTORIES)})")
    kind = cfg['type']
    if kind not in _FACTORIES:
        raise ValueError(f'trajectory config: unknown type {kind!r} '
                         f'(allowed: {sorted(_FACTORIES)})')
    factory, allowed = _FACTORIES[kind]
    params = {k: v for k, v in cfg.items() if k != 'type'}
    unknown = sorted(set(params) - set(allowed))
    if unknown:
        raise ValueError(f'trajectory config {kind!r}: unknown key(s) {unknown} '
                         f'(allowed: {list(allowed)})')
    if factory is not None:
        try:
            return factory(**params)
        except TypeError as exc:  # a required argument is missing
            raise ValueError(f'trajectory config {kind!r}: {exc}') from None
    if 'points' not in params:
        raise ValueError("trajectory config 'waypoints': missing key 'points'")
    common = {k: params[k] for k in ('yaws', 'order', 'start_derivs', 'start_yaw_derivs')
              if k in params}
    if 'times' in params:
        extra = sorted({'v_max', 'a_max', 't0'} & set(params))
        if extra:
            raise ValueError(f"trajectory config 'waypoints': give either 'times' or "
                             f"'v_max'/'a_max', not both (got {extra} with 'times')")
        return WaypointTrajectory(params['times'], params['points'], **common)
    missing = [k for k in ('v_max', 'a_max') if k not in params]
    if missing:
        raise ValueError(f"trajectory config 'waypoints': without 'times', "
                         f'{missing} must be given')
    return WaypointTrajectory.from_limits(params['points'], params['v_max'],
                                          params['a_max'], t0=params.get('t0', 0.0),
                                          **common)
