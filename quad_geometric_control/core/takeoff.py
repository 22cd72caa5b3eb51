"""Take off from where the vehicle is and join a plan at its start (no ROS).

A plan (the paper's helix, a hover point, ...) is written from t = 0 at its start point;
a real vehicle starts disarmed on the ground, wherever it is, and cannot follow a
reference that jumps there. :class:`TakeoffJoin` is the plan guidance flies instead:

1. ``ground`` — hold the position of the vehicle's first odometry (the ground point G)
   until the vehicle is ours (``active``: armed in OFFBOARD);
2. ``climb`` — a rest-to-rest septic (C³) segment from G to the plan's start point H,
   timed from ``climb_v_max`` / ``climb_a_max`` (default ``v_max`` / ``a_max``: a
   plan as hard as the helix needs limits a takeoff should not use);
3. ``settle`` — hold H until the vehicle is within ``join_position`` of it and slower
   than ``join_speed`` for ``settle_s`` (the estimate and the thrust calibration settle);
4. ``join`` — the plan's clock starts (τ = 0 now); a septic segment from rest at H to the
   plan's state (position, velocity, acceleration, jerk) at τ = ``join_s``, so a plan that
   starts moving (the helix starts at 1.3 m/s) is joined without a jump;
5. ``plan`` — the plan itself, at τ = t − t_join.

A plan whose points over its first ``horizon_s`` (or to its end) come below
``min_height`` above the ground point is shifted up by the difference, with
:attr:`shift_reason` saying so (the paper's helix starts at ground level, z = 0, and in
NED its climb rate of +0.4 m/s descends).

Times are the caller's clock (s). The references are core FlatOutputs (NED).
"""
from __future__ import annotations

import math

import numpy as np

from .types import FlatOutput

__all__ = ['Septic', 'TakeoffJoin']


class Septic:
    """x(τ) on τ ∈ [0, T] matching position, velocity, acceleration and jerk at both ends
    (one 7th-degree polynomial per axis); constant beyond the ends' states is not
    extrapolated: τ is clamped to [0, T]."""

    def __init__(self, T: float, start, end):
        if not (math.isfinite(T) and T > 0.0):
            raise ValueError(f'segment duration must be finite and > 0 s, got {T!r}')
        self.T = float(T)
        s = [np.asarray(x, float).reshape(3) for x in start]
        e = [np.asarray(x, float).reshape(3) for x in end]
        A = np.zeros((8, 8))
        for k in range(4):                       # derivative k at τ = 0 and τ = T
            for n in range(k, 8):
                c = math.factorial(n) / math.factorial(n - k)
                if n == k:
                    A[k, n] = c
                A[4 + k, n] = c * self.T ** (n - k)
        rhs = np.vstack(s + e)                   # (8, 3)
        self.coef = np.linalg.solve(A, rhs)      # (8, 3)

    def derivs(self, tau: float, order: int = 4):
        """[x, ẋ, ẍ, x⁽³⁾, x⁽⁴⁾][:order + 1] at τ (clamped to [0, T])."""
        tau = min(max(float(tau), 0.0), self.T)
        out = []
        for k in range(order + 1):
            v = np.zeros(3)
            for n in range(k, 8):
                v += math.factorial(n) / math.factorial(n - k) * tau ** (n - k) * self.coef[n]
            out.append(v)
        return out

    def max_speed_accel(self, samples: int = 200) -> tuple[float, float]:
        ts = np.linspace(0.0, self.T, samples)
        v = max(np.linalg.norm(self.derivs(t, 2)[1]) for t in ts)
        a = max(np.linalg.norm(self.derivs(t, 2)[2]) for t in ts)
        return float(v), float(a)


def _rest_to_rest_time(distance: float, v_max: float, a_max: float) -> float:
    """Duration of a septic rest-to-rest move of ``distance`` within v_max, a_max: its
    peak speed is 35/16 d/T, its peak acceleration 7.51 d/T² (the septic's constants)."""
    return max(1.0, 35.0 / 16.0 * distance / v_max, math.sqrt(7.51 * distance / a_max))


class TakeoffJoin:
    """The plan flown from the ground (see the module docstring).

    Parameters
    ----------
    plan : a core trajectory written from τ = 0 at its start (``sample(τ)`` → FlatOutput,
        ``t_end`` may be inf).
    v_max, a_max : limits for the climb and the join, m/s, m/s².
    climb_v_max, climb_a_max : the climb's own limits, m/s, m/s² (None: v_max, a_max).
    min_height : the plan's lowest point over ``horizon_s`` stays this far above the
        ground point, m.
    horizon_s : how much of an endless plan is checked for ground clearance, s.
    join_s : duration of the join segment, s (lengthened until within the limits).
    join_position, join_speed, settle_s : the vehicle is "at the start" within these, for
        this long (m, m/s, s).
    """

    def __init__(self, plan, v_max: float, a_max: float, min_height: float = 1.0,
                 horizon_s: float = 30.0, join_s: float = 3.0, join_position: float = 0.15,
                 join_speed: float = 0.2, settle_s: float = 1.0,
                 climb_v_max: float | None = None, climb_a_max: float | None = None):
        climb_v_max = v_max if climb_v_max is None else climb_v_max
        climb_a_max = a_max if climb_a_max is None else climb_a_max
        for name, val in (('v_max', v_max), ('a_max', a_max), ('horizon_s', horizon_s),
                          ('join_s', join_s), ('climb_v_max', climb_v_max),
                          ('climb_a_max', climb_a_max)):
            if not (math.isfinite(val) and val > 0.0):
                raise ValueError(f'takeoff: {name} must be finite and > 0, got {val!r}')
        for name, val in (('min_height', min_height), ('join_position', join_position),
                          ('join_speed', join_speed), ('settle_s', settle_s)):
            if not (math.isfinite(val) and val >= 0.0):
                raise ValueError(f'takeoff: {name} must be finite and >= 0, got {val!r}')
        self.plan = plan
        self.v_max, self.a_max = float(v_max), float(a_max)
        self.climb_v_max, self.climb_a_max = float(climb_v_max), float(climb_a_max)
        self.min_height = float(min_height)
        self.horizon_s = float(horizon_s)
        self.join_s = float(join_s)
        self.join_position, self.join_speed = float(join_position), float(join_speed)
        self.settle_s = float(settle_s)
        self.phase = 'ground'
        self.t_start, self.t_end = -math.inf, math.inf
        self.ground: np.ndarray | None = None
        self.shift = np.zeros(3)
        self.shift_reason: str | None = None
        self.t_join: float | None = None
        self._climb: Septic | None = None
        self._t_climb = 0.0
        self._join: Septic | None = None
        self._near_since: float | None = None
        self.events: list[tuple[float, str]] = []

    # ------------------------------------------------------------------ the plan
    def _plan(self, tau: float) -> FlatOutput:
        ref = self.plan.sample(tau)
        return FlatOutput(t=ref.t, b=ref.b + self.shift, v=ref.v, a=ref.a, j=ref.j, s=ref.s,
                          yaw=ref.yaw, yaw_rate=ref.yaw_rate, yaw_acc=ref.yaw_acc)

    @property
    def start_point(self) -> np.ndarray:
        """H: the (shifted) plan's start, NED."""
        return self._plan(0.0).b

    def _place(self, ground) -> None:
        self.ground = np.asarray(ground, float).copy()
        end = self.plan.t_end if math.isfinite(self.plan.t_end) else self.horizon_s
        taus = np.linspace(0.0, max(end, 0.0), 400)
        lowest = max(float(self.plan.sample(t).b[2]) for t in taus)   # NED: largest z
        ceiling = self.ground[2] - self.min_height
        if lowest > ceiling:
            self.shift = np.array([0.0, 0.0, ceiling - lowest])
            self.shift_reason = (f'the plan comes to {self.ground[2] - lowest:+.2f} m above the '
                                 f'ground point within its first {end:g} s; shifted up by '
                                 f'{lowest - ceiling:.2f} m to keep {self.min_height:g} m')

    # ------------------------------------------------------------------ stepping
    def update(self, t: float, b, v, active: bool) -> str:
        """Advance with the vehicle's state (NED position b, velocity v at time t) and
        whether it follows our setpoints (``active``). Returns the phase."""
        t = float(t)
        b = np.asarray(b, float)
        if self.ground is None:
            self._place(b)
        if self.phase == 'ground' and active:
            H = self.start_point
            T = _rest_to_rest_time(float(np.linalg.norm(H - self.ground)), self.climb_v_max,
                                   self.climb_a_max)
            z3 = np.zeros(3)
            self._climb = Septic(T, (self.ground, z3, z3, z3), (H, z3, z3, z3))
            self._t_climb = t
            self._to('climb', t, f'climbing to the plan start {np.round(H, 2).tolist()} '
                                 f'in {T:.1f} s')
        elif self.phase == 'climb' and t >= self._t_climb + self._climb.T:
            self._to('settle', t, 'at the plan start: waiting for the vehicle')
        elif self.phase == 'settle':
            near = (np.linalg.norm(b - self.start_point) <= self.join_position
                    and np.linalg.norm(np.asarray(v, float)) <= self.join_speed)
            if not near:
                self._near_since = None
            elif self._near_since is None:
                self._near_since = t
            if near and t - self._near_since >= self.settle_s:
                self._start_join(t)
        elif self.phase == 'join' and t >= self.t_join + self._join.T:
            self._to('plan', t, 'on the plan')
        return self.phase

    def _start_join(self, t: float) -> None:
        z3 = np.zeros(3)
        T = self.join_s
        for _ in range(8):
            end = self._plan(T)
            seg = Septic(T, (self.start_point, z3, z3, z3), (end.b, end.v, end.a, end.j))
            vm, am = seg.max_speed_accel()
            if vm <= 1.05 * self.v_max and am <= 1.05 * self.a_max:
                break
            T *= 1.5
        self._join, self.t_join = seg, t
        self.t_start = t
        if math.isfinite(self.plan.t_end):
            self.t_end = t + self.plan.t_end
        self._to('join', t, f"plan clock started at t = {t:.3f} s; joining it in {T:.1f} s")

    def _to(self, phase: str, t: float, why: str) -> None:
        self.phase = phase
        self.events.append((t, f'{phase}: {why}'))

    # ------------------------------------------------------------------ reference
    def sample(self, t: float) -> FlatOutput:
        """The reference at t (NED), for the phase reached by the last :meth:`update`."""
        t = float(t)
        z3 = np.zeros(3)
        if self.phase == 'ground':
            b = self.ground if self.ground is not None else z3
            return FlatOutput(t=t, b=b.copy(), v=z3, a=z3, j=z3, s=z3)
        if self.phase in ('climb', 'settle'):
            if self.phase == 'settle':
                return FlatOutput(t=t, b=self.start_point, v=z3, a=z3, j=z3, s=z3,
                                  yaw=self._plan(0.0).yaw)
            b, v, a, j, s = self._climb.derivs(t - self._t_climb)
            return FlatOutput(t=t, b=b, v=v, a=a, j=j, s=s, yaw=self._plan(0.0).yaw)
        tau = t - self.t_join
        if self.phase == 'join' and tau < self._join.T:
            b, v, a, j, s = self._join.derivs(tau)
            ref = self._plan(tau)
            return FlatOutput(t=t, b=b, v=v, a=a, j=j, s=s, yaw=ref.yaw,
                              yaw_rate=ref.yaw_rate, yaw_acc=ref.yaw_acc)
        ref = self._plan(tau)
        return FlatOutput(t=t, b=ref.b, v=ref.v, a=ref.a, j=ref.j, s=ref.s, yaw=ref.yaw,
                          yaw_rate=ref.yaw_rate, yaw_acc=ref.yaw_acc)

    def sample_many(self, ts) -> dict:
        refs = [self.sample(t) for t in ts]
        return {'b': np.array([r.b for r in refs])}
