"""Rotors: speed limits, first-order motor dynamics, rotor speeds → wrench (eq. 44 forward).

The wrench of four rotors spinning at ω̄_i is u = [f, τ1, τ2, τ3]ᵀ = K [ω̄1², …, ω̄4²]ᵀ with K
the matrix of eq. (44) — imported from the mixer law (``core/laws/mixer.py``, ``mixer_matrix``),
so that the plant and the mixer cannot disagree on rotor layout or signs.

Motor dynamics (not in the paper, whose plant takes f and τ directly; DESIGN §5). Each rotor
speed ω follows its command c through a first-order lag with time constant τ_m, optionally
with a rate limit a_max:

    τ_m ω̇ = c − ω,      |ω̇| ≤ a_max,      ω_min ≤ ω ≤ ω_max.

The command is clipped to [ω_min, ω_max]; the lag moves ω monotonically from its current
value toward c, so the state stays in the band. The command is held over a step h (the
controllers' zero-order hold) and the lag is integrated exactly over the step — the exact
discretisation of the first-order lag:

    ω(t_k + s) = c + (ω_k − c) e^{−s/τ_m},         ω_{k+1} = c + (ω_k − c) E,   E = e^{−h/τ_m}.

With a rate limit, while |c − ω| > a_max τ_m the speed ramps at ±a_max (the lag would ask
for more), then follows that exponential; both phases are integrated exactly
(:func:`lag_step`). The LGVI holds the wrench over the step, so the plant is driven by the
step average of u — K times the exact average of ω², which for the pure lag is

    ⟨ω²⟩ = c² + 2 c d τ_m (1 − E)/h + d² τ_m (1 − E²)/(2h),      d = ω_k − c,

i.e. the impulse of every rotor's thrust and drag torque over the step is exact.
τ_m = 0 and no rate limit is the instantaneous rotor: ω_{k+1} = c, ⟨ω²⟩ = c², taken from the
squared command itself so that the wrench is K ω̄²_cmd to the last bit.

Two forms side by side, tested equal: :meth:`RotorModel.step` / :meth:`RotorModel.wrench`
on Python floats (one vehicle) and :meth:`RotorModel.step_batch` /
:meth:`RotorModel.wrench_batch` on (4, N) arrays (the batch fleet).
"""
from __future__ import annotations

import math

import numpy as np

from ..laws.mixer import RotorParams, mixer_matrix

__all__ = ['RotorModel', 'lag_step']


def lag_step(w0: float, c: float, h: float, tau_m: float, a_max: float = math.inf):
    """Exact step of τ_m ω̇ = c − ω with |ω̇| ≤ a_max over a held command c.

    w0, c : rotor speed at the start of the step and command, rad/s; h : step, s;
    tau_m : time constant, s (0: instantaneous); a_max : rate limit, rad/s² (inf: none).

    Returns (ω(h), ∫₀ʰ ω² dt) in rad/s and rad²/s. Phase 1, while |c − ω| > a_max τ_m: the
    ramp ω = w0 ± a_max s (∫ω² of a linear ω is s (ω_a² + ω_a ω_b + ω_b²)/3); phase 2: the
    exponential c + (ω₁ − c) e^{−s/τ_m} (τ_m = 0: ω = c).
    """
    e = c - w0
    i1, t2, w1 = 0.0, h, w0
    if a_max != math.inf and abs(e) > a_max * tau_m:
        t1 = (abs(e) - a_max * tau_m) / a_max
        ramp = a_max if e > 0.0 else -a_max
        if t1 >= h:
            wh = w0 + ramp * h
            return wh, h * (w0 * w0 + w0 * wh + wh * wh) / 3.0
        w1 = w0 + ramp * t1
        i1 = t1 * (w0 * w0 + w0 * w1 + w1 * w1) / 3.0
        t2 = h - t1
    if tau_m == 0.0:
        return c, i1 + c * c * t2
    d = w1 - c
    x = t2 / tau_m
    om1 = -math.expm1(-x)            # 1 − E, accurate for x ≪ 1
    om2 = -math.expm1(-2.0 * x)      # 1 − E²
    return (c + d * math.exp(-x),
            i1 + c * c * t2 + 2.0 * c * d * tau_m * om1 + 0.5 * d * d * tau_m * om2)


def _lag_step_batch(w0, c, h, tau_m, a_max):
    """:func:`lag_step` on arrays (any shape); a_max = inf for no rate limit."""
    e = c - w0
    if a_max != math.inf:
        t1 = np.clip((np.abs(e) - a_max * tau_m) / a_max, 0.0, h)
        w1 = w0 + np.copysign(a_max, e) * t1
        i1 = t1 * (w0 * w0 + w0 * w1 + w1 * w1) / 3.0
    else:
        t1, w1, i1 = 0.0, w0, 0.0
    t2 = h - t1
    if tau_m == 0.0:
        return np.where(t2 > 0.0, c, w1), i1 + c * c * t2
    d = w1 - c
    x = t2 / tau_m
    return (c + d * np.exp(-x),
            i1 + c * c * t2 + 2.0 * c * d * tau_m * -np.expm1(-x)
            + 0.5 * d * d * tau_m * -np.expm1(-2.0 * x))


def _nonneg_finite(value, name: str, unit: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be a number ({unit}), got {value!r}') from None
    if not (math.isfinite(x) and x >= 0.0):
        raise ValueError(f'{name} must be finite and >= 0 ({unit}), got {value!r}')
    return x


class RotorModel:
    """Four rotors: command ω̄²_cmd → limits → motor lag → step-average wrench (eq. 44).

    Parameters
    ----------
    rotor : RotorParams — k_f (N s²/rad²), c_τf (m), arm D (m) and the speed band
        [omega_min, omega_max] (rad/s) the rotors can actually reach.
    h : step, s (> 0).
    time_constant : τ_m, s (≥ 0; 0 = instantaneous).
    accel_max : rate limit |ω̇| ≤ a_max, rad/s² (≥ 0; 0 = none).
    """

    def __init__(self, rotor: RotorParams, h: float, time_constant: float = 0.0,
                 accel_max: float = 0.0):
        self.rotor = rotor
        self.h = float(h)
        if not (math.isfinite(self.h) and self.h > 0.0):
            raise ValueError(f'h must be finite and > 0 (s), got {h!r}')
        self.tau_m = _nonneg_finite(time_constant, 'vehicle.motor_time_constant', 's')
        a = _nonneg_finite(accel_max, 'vehicle.rotor_accel_max', 'rad/s^2')
        self.a_max = a if a > 0.0 else math.inf
        if not 0.0 <= rotor.omega_min < rotor.omega_max:
            raise ValueError(f'rotor speed band must satisfy 0 <= omega_min < omega_max, got '
                             f'[{rotor.omega_min}, {rotor.omega_max}] rad/s')
        self.K = mixer_matrix(rotor.k_f, rotor.k_tau, rotor.D)
        self._K16 = tuple(self.K.reshape(16).tolist())
        self.lo, self.hi = float(rotor.omega_min), float(rotor.omega_max)
        self.lo2, self.hi2 = rotor.omega_min ** 2, rotor.omega_max ** 2   # as the mixer's band
        #: instantaneous rotors: the squared command (clipped) is the wrench's ω̄²
        self.instant = self.tau_m == 0.0 and self.a_max == math.inf
        self._pure_lag = self.tau_m > 0.0 and self.a_max == math.inf
        if self._pure_lag:
            x = self.h / self.tau_m
            self._E = math.exp(-x)
            self._a1 = 2.0 * self.tau_m * -math.expm1(-x) / self.h          # 2 τ_m (1 − E)/h
            self._a2 = 0.5 * self.tau_m * -math.expm1(-2.0 * x) / self.h    # τ_m (1 − E²)/(2h)

    def __repr__(self) -> str:
        return (f'RotorModel(band=[{self.lo}, {self.hi}] rad/s, tau_m={self.tau_m} s, '
                f'a_max={self.a_max} rad/s^2, h={self.h} s)')

    def hover_speed(self, mass: float, g: float) -> float:
        """√(m g / (4 k_f)) clipped to the band, rad/s: the speed of a hover."""
        w = math.sqrt(max(float(mass) * float(g), 0.0) / (4.0 * self.rotor.k_f))
        return min(max(w, self.lo), self.hi)

    # -- one vehicle (floats) ------------------------------------------------------------
    def step(self, omega, w0, w1, w2, w3):
        """One step for the squared command (w0…w3, rad²/s², floats) from the rotor speeds
        ``omega`` (4 floats, rad/s). Returns (ω_{k+1} as 4 floats, ⟨ω²⟩ as 4 floats)."""
        lo2, hi2 = self.lo2, self.hi2
        w0 = lo2 if w0 < lo2 else (hi2 if w0 > hi2 else w0)
        w1 = lo2 if w1 < lo2 else (hi2 if w1 > hi2 else w1)
        w2 = lo2 if w2 < lo2 else (hi2 if w2 > hi2 else w2)
        w3 = lo2 if w3 < lo2 else (hi2 if w3 > hi2 else w3)
        sqrt = math.sqrt
        if self.instant:
            return (sqrt(w0), sqrt(w1), sqrt(w2), sqrt(w3)), (w0, w1, w2, w3)
        cs = (sqrt(w0), sqrt(w1), sqrt(w2), sqrt(w3))
        if self._pure_lag:
            E, a1, a2 = self._E, self._a1, self._a2
            nxt, msq = [], []
            for o, c in zip(omega, cs):
                d = o - c
                nxt.append(c + d * E)
                msq.append(c * c + d * (c * a1 + d * a2))
            return tuple(nxt), tuple(msq)
        h = self.h
        out = [lag_step(o, c, h, self.tau_m, self.a_max) for o, c in zip(omega, cs)]
        return tuple(x[0] for x in out), tuple(x[1] / h for x in out)

    def wrench(self, w0, w1, w2, w3):
        """u = K ω̄² (eq. 44) on floats: (f N, τ1, τ2, τ3 N·m FRD), summed in rotor order."""
        K = self._K16
        return (K[0] * w0 + K[1] * w1 + K[2] * w2 + K[3] * w3,
                K[4] * w0 + K[5] * w1 + K[6] * w2 + K[7] * w3,
                K[8] * w0 + K[9] * w1 + K[10] * w2 + K[11] * w3,
                K[12] * w0 + K[13] * w1 + K[14] * w2 + K[15] * w3)

    # -- N vehicles ((4, N) arrays) ------------------------------------------------------
    def step_batch(self, omega, w_cmd, out):
        """:meth:`step` for (4, N) arrays: rotor speeds ``omega`` (None for instantaneous
        rotors, which need none) and squared commands ``w_cmd``; ``out`` a (4, N) buffer for
        the clipped command. Returns (ω_{k+1}, ⟨ω²⟩), (4, N) each; with instantaneous rotors
        both are ``out`` (read ω as its square root)."""
        wc = np.clip(w_cmd, self.lo2, self.hi2, out=out)
        if self.instant:
            return wc, wc
        c = np.sqrt(wc)
        if self._pure_lag:
            d = omega - c
            return c + d * self._E, c * c + d * (c * self._a1 + d * self._a2)
        nxt, integral = _lag_step_batch(omega, c, self.h, self.tau_m, self.a_max)
        return nxt, integral / self.h

    def wrench_batch(self, w):
        """u = K ω̄² for (4, N) squared speeds: f (N,) N and τ (3, N) N·m FRD (views)."""
        u = self.K @ w
        return u[0], u[1:]
