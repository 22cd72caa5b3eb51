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
4. ``join`` — the plan's clock starts and speeds up from rest to full rate over
   T = ``join_s``: the reference is the plan at its own time σ(τ), τ = t − t_join, with
   σ̇ = r(τ/T), r the septic smoothstep (r(0) = 0, r(1) = 1, r′ = r″ = r‴ = 0 at both
   ends). Its derivatives follow by the chain rule (Faà di Bruno, to the snap), so the
   reference leaves H at rest (velocity to snap zero) and is the plan itself, exactly,
   from τ = T on, where σ(T) = T/2. A plan that starts moving (the helix starts at
   1.3 m/s, 5.9 m/s² round its circle) is joined as a slow helix whose speed and
   acceleration grow smoothly to the plan's (σ̇ v, σ̇² a + σ̈ v), over ~1.5 of its
   periods for T = 3 s, rather than by a segment that has to reach the plan's full
   acceleration and jerk at its end;
5. ``plan`` — the plan itself, at σ = t − t_join − T/2.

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

__all__ = ['ClockRamp', 'Septic', 'TakeoffJoin']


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


def _smoothstep7(u: float):
    """r(u) = 35u⁴ − 84u⁵ + 70u⁶ − 20u⁷ on [0, 1] (clamped), with r′, r″, r‴ and its
    integral R(u) = 7u⁵ − 14u⁶ + 10u⁷ − 2.5u⁸ (R(1) = 1/2): (R, r, r′, r″, r‴)."""
    u = min(max(float(u), 0.0), 1.0)
    u2, u3 = u * u, u * u * u
    return (u2 * u3 * (7.0 - 14.0 * u + 10.0 * u2 - 2.5 * u3),
            u2 * u2 * (35.0 - 84.0 * u + 70.0 * u2 - 20.0 * u3),
            u3 * (140.0 - 420.0 * u + 420.0 * u2 - 140.0 * u3),
            u2 * (420.0 - 1680.0 * u + 2100.0 * u2 - 840.0 * u3),
            u * (840.0 - 5040.0 * u + 8400.0 * u2 - 4200.0 * u3))


class ClockRamp:
    """The plan flown on a clock that speeds up from rest: σ(τ) = T R(τ/T) for τ ≤ T,
    σ = τ − T/2 beyond (see the module docstring, phase ``join``)."""

    def __init__(self, T: float, plan):
        if not (math.isfinite(T) and T > 0.0):
            raise ValueError(f'join duration must be finite and > 0 s, got {T!r}')
        self.T, self.plan = float(T), plan

    def sigma(self, tau: float) -> float:
        tau = max(float(tau), 0.0)
        return self.T * _smoothstep7(tau / self.T)[0] if tau < self.T else tau - 0.5 * self.T

    def sample(self, tau: float):
        """(b, v, a, j, s, yaw, yaw_rate, yaw_acc) of the plan at σ(τ), differentiated in τ."""
        tau = max(float(tau), 0.0)
        T = self.T
        R, d1, r1, r2, r3 = _smoothstep7(tau / T)
        sig = T * R if tau < T else tau - 0.5 * T
        if tau >= T:
            d1, r1, r2, r3 = 1.0, 0.0, 0.0, 0.0
        d2, d3, d4 = r1 / T, r2 / (T * T), r3 / (T * T * T)     # σ̈, σ⃛, σ⁽⁴⁾
        p = self.plan(sig)
        x1, x2, x3, x4 = p.v, p.a, p.j, p.s
        v = d1 * x1
        a = d2 * x1 + d1 * d1 * x2
        j = d3 * x1 + 3.0 * d1 * d2 * x2 + d1 ** 3 * x3
        s = (d4 * x1 + (4.0 * d1 * d3 + 3.0 * d2 * d2) * x2 + 6.0 * d1 * d1 * d2 * x3
             + d1 ** 4 * x4)
        yaw_rate = d1 * p.yaw_rate
        yaw_acc = d2 * p.yaw_rate + d1 * d1 * p.yaw_acc
        return p.b, v, a, j, s, p.yaw, yaw_rate, yaw_acc

    def tau_of(self, sigma: float) -> float:
        """τ at which the ramped clock reads ``sigma`` (σ is increasing: σ̇ = r ≥ 0)."""
        sigma = max(float(sigma), 0.0)
        if sigma >= 0.5 * self.T:
            return sigma + 0.5 * self.T
        lo, hi = 0.0, self.T
        for _ in range(60):                      # bisection to below 1e-15 T
            mid = 0.5 * (lo + hi)
            if self.sigma(mid) < sigma:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    def max_speed_accel(self, samples: int | None = None) -> tuple[float, float]:
        """Peak speed and acceleration over the ramp, sampled every 0.05 s at least (a
        lengthened ramp spans many periods of a fast plan)."""
        n = samples if samples is not None else max(200, math.ceil(20.0 * self.T) + 1)
        got = [self.sample(t) for t in np.linspace(0.0, self.T, n)]
        return (float(max(np.linalg.norm(g[1]) for g in got)),
                float(max(np.linalg.norm(g[2]) for g in got)))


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
    join_s : duration T of the clock ramp, s (lengthened by 1.5× up to 8 times until the
        ramp stays within 1.05 × v_max, a_max; a plan that exceeds them on its own is
        joined over the longest, with a warning in :attr:`warnings`).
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
        self._join: ClockRamp | None = None
        self._near_since: float | None = None
        self.events: list[tuple[float, str]] = []
        self.warnings: list[str] = []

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
        T = self.join_s
        for attempt in range(9):
            ramp = ClockRamp(T, self._plan)
            vm, am = ramp.max_speed_accel()
            within = vm <= 1.05 * self.v_max and am <= 1.05 * self.a_max
            if within or attempt == 8:
                break
            T *= 1.5
        if not within:
            self.warnings.append(
                f'the plan exceeds the limits on its own: joining over {T:.1f} s still asks '
                f'{vm:.2f} m/s, {am:.2f} m/s^2 (v_max {self.v_max:g}, a_max {self.a_max:g})')
        self._join, self.t_join = ramp, t
        self.t_start = t
        if math.isfinite(self.plan.t_end):      # the plan's end may come inside the ramp
            self.t_end = t + ramp.tau_of(self.plan.t_end)
        self._to('join', t, f"plan clock started at t = {t:.3f} s; joining it in {T:.1f} s "
                            f"(its clock speeds up to full rate, {0.5 * T:.1f} s behind)")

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
        b, v, a, j, s, yaw, yaw_rate, yaw_acc = self._join.sample(t - self.t_join)
        return FlatOutput(t=t, b=b, v=v, a=a, j=j, s=s, yaw=yaw, yaw_rate=yaw_rate,
                          yaw_acc=yaw_acc)

    def sample_many(self, ts) -> dict:
        refs = [self.sample(t) for t in ts]
        return {'b': np.array([r.b for r in refs])}
