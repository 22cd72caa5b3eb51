"""A velocity consistent with the position estimate: removes an estimator's slow velocity
error before eq. (17) sees it (our addition; not in the paper, whose odometry is exact).

Why: PX4's EKF2 on SIH reports a velocity that disagrees with the derivative of its own
position by 0.07–0.16 m/s, varying over seconds (GPS fixes move the position; the velocity
follows the IMU). Eq. (17) at rest balances P b̃ + L_v δv = 0, so such a δv moves the
vehicle by −P⁻¹ L_v δv off its reference *in the estimate's own frame* (0.66 δv with P = 38,
L_v = 25: ~0.1 m) — measured on SIH as the largest part of the tracking error.

The filter: with the estimate (b_e, v_e) modelled as v_e = ḃ_e + δ and δ slow,

    b̂' = v_e − δ̂ + k₁ (b_e − b̂),     δ̂' = −k₂ (b_e − b̂),     v = v_e − δ̂,

k₁ = 2ω, k₂ = ω² (ω = 2π ``corner_hz``, critically damped): e = b_e − b̂ obeys
ë + k₁ ė + k₂ e = −δ̇, so a constant δ is learnt exactly with the error decaying as
(1 + ω t) e^(−ω t), and v − ḃ_e → 0 below ω; above ω, v is the estimator's velocity. The
position is passed on unchanged. Seen from δ, δ̂ = k₂/(s² + k₁ s + k₂) δ: a critically
damped low-pass at ω; what is left, δ − δ̂, is a high-pass (×0.2 at ω/10, ×1 near ω).

Discretised per sample with the sample's own Δt: predict b̂ by the trapezoid rule with
the last corrected velocity and this sample's v_e − δ̂ (so a consistent estimate of a
smooth motion leaves an innovation of O(jerk Δt³/12) only), then correct with the
innovation; stable for ω Δt < 1 (checked: ``corner_hz`` < 1/(2π Δt_max)).

Learning only in quasi-steady flight: while the estimated acceleration (the velocity's
derivative, low-passed over ``accel_tau_s``) exceeds ``max_accel`` the innovation is not
used — δ̂ is held and b̂ follows b_e. A position estimate that lags in a hard manoeuvre
(τ a for a lag τ) would otherwise be learnt as a "bias" and take damping out of eq. (17)
when it is needed. The default 8 m/s² leaves the paper's helix (5–6 m/s²) learning and
holds through harder manoeuvres.

Safety: |δ̂| is clamped to ``max_correction`` (m/s per axis); samples more than
``max_dt_s`` apart (a gap) or time going backwards restart from b̂ = b_e keeping δ̂ (the
estimator's error persists).
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from .types import RigidBodyState

__all__ = ['ConsistentVelocity']


class ConsistentVelocity:
    """``filter(state) -> state`` with v replaced by v_e − δ̂ (module docstring).

    corner_hz : ω/2π, Hz (> 0); max_dt_s : the longest sample interval integrated
    (longer is a gap: b̂ restarts); max_correction : |δ̂_i| bound, m/s; max_accel : learn
    only below this estimated acceleration, m/s² (inf: always); accel_tau_s : its
    low-pass time constant, s. Units SI, any frame (the core's NED here). State: b̂, δ̂,
    the last t, v_e and v, the filtered acceleration.
    """

    def __init__(self, corner_hz: float, max_dt_s: float = 0.1, max_correction: float = 0.5,
                 max_accel: float = 8.0, accel_tau_s: float = 0.2):
        if not (math.isfinite(corner_hz) and corner_hz > 0.0):
            raise ValueError(f'corner_hz must be > 0 and finite, got {corner_hz!r}')
        w = 2.0 * math.pi * float(corner_hz)
        if w * max_dt_s >= 1.0:
            raise ValueError(f'corner_hz {corner_hz:g} Hz too high for samples up to '
                             f'{max_dt_s:g} s apart: need 2 pi f dt < 1 (f < '
                             f'{1.0 / (2.0 * math.pi * max_dt_s):.2f} Hz)')
        if not max_correction > 0.0:
            raise ValueError(f'max_correction must be > 0 (m/s), got {max_correction!r}')
        if not (max_accel > 0.0 and accel_tau_s > 0.0):
            raise ValueError(f'max_accel, accel_tau_s must be > 0, got {max_accel!r}, '
                             f'{accel_tau_s!r}')
        self.max_accel, self.accel_tau = float(max_accel), float(accel_tau_s)
        self.accel = np.zeros(3)       # the estimate's acceleration, low-passed
        self.held = 0                  # samples not learnt from (manoeuvring)
        self._ve = None
        self.k1, self.k2 = 2.0 * w, w * w
        self.max_dt, self.max_corr = float(max_dt_s), float(max_correction)
        self.delta = np.zeros(3)
        self._b = None
        self._v = None
        self._t = None
        self.resets = 0

    @property
    def correction(self) -> np.ndarray:
        """δ̂, m/s: what is subtracted from the estimator's velocity."""
        return self.delta.copy()

    def filter(self, state: RigidBodyState) -> RigidBodyState:
        b, v, t = state.b, state.v, float(state.t)
        if self._b is None or not (0.0 < t - self._t <= self.max_dt):
            if self._b is not None:
                self.resets += 1
            self._b = b.copy()
            self.accel = np.zeros(3)
        else:
            dt = t - self._t
            self.accel += (dt / (self.accel_tau + dt)) * ((v - self._ve) / dt - self.accel)
            if float(np.linalg.norm(self.accel)) > self.max_accel:   # manoeuvring: hold
                self.held += 1
                self._b = b.copy()
            else:
                bh = self._b + (0.5 * dt) * (self._v + (v - self.delta))   # trapezoid
                e = b - bh                                  # innovation
                self._b = bh + (self.k1 * dt) * e
                self.delta = np.clip(self.delta - (self.k2 * dt) * e, -self.max_corr,
                                     self.max_corr)
        self._t = t
        self._ve = v.copy()
        out = v - self.delta
        self._v = out
        return replace(state, v=out)
