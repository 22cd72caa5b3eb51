"""Rotor mixing, paper §5.1, eq. (44), with saturation by priority.

Rotor layout (plus configuration, FRD body, as eq. 44's K implies): rotor 1 on +b1
(front), 2 on +b2 (right), 3 on −b1 (back), 4 on −b2 (left), each at distance D from the
centre. Each rotor gives thrust f_i = k_f ω̄_i² along −b3 and a drag torque ±k_τ ω̄_i²
about b3. The wrench u = [f, τ1, τ2, τ3] is u = K [ω̄1², ω̄2², ω̄3², ω̄4²]ᵀ with

        ⎡  k_f     k_f     k_f     k_f  ⎤
    K = ⎢  0     −k_f D    0      k_f D ⎥      (eq. 44, first row +k_f: NOTES item 3a)
        ⎢ k_f D    0     −k_f D    0    ⎥
        ⎣ −k_τ    k_τ    −k_τ     k_τ   ⎦

The paper prints the first row as −k_f, which makes f < 0 for any rotor speeds, while
eq. (18) gives f ≈ m g > 0 as a magnitude along −b3; with f a magnitude the row is +k_f.
Torque signs, from r_i × (−f_i e3): rotor 1 at D e1 gives +τ2 (nose up), rotor 2 at D e2
gives −τ1, so a positive roll torque τ1 comes from rotor 4 (left) — tested. Rotors 2 and 4
spin so that their drag torque on the body is +b3 (k_τ > 0), rotors 1 and 3 the other way.

Saturation (our choice; the paper has none): rotor speeds squared are limited to
[ω_min², ω_max²]. When the command is infeasible we keep, in this order,
1. roll and pitch torque (scaled down together only if they alone do not fit),
2. collective thrust (moved as little as possible to make room for roll/pitch),
3. yaw torque (scaled down to what is left) —
the priority of PX4's multirotor allocator ("airmode off"): attitude authority first,
yaw last because a quadrotor's yaw authority is ~400× weaker (NOTES item 14). A plain
per-rotor clip instead loses thrust and roll/pitch authority together and the vehicle
falls. The mixer returns the wrench actually produced, K ω̄².
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ['RotorParams', 'mixer_matrix', 'Mixer', 'MixResult']


@dataclass(frozen=True)
class RotorParams:
    """k_f thrust coefficient (N·s²/rad²), c_tauf = k_τ/k_f torque-to-thrust ratio (m),
    D arm length (m), omega_min / omega_max rotor speed limits (rad/s)."""

    k_f: float = 2.5e-5
    c_tauf: float = 8.004e-4
    D: float = 0.315
    omega_min: float = 100.0
    omega_max: float = 1000.0

    @property
    def k_tau(self) -> float:
        return self.k_f * self.c_tauf

    @property
    def thrust_max(self) -> float:
        """Largest collective thrust, N."""
        return 4.0 * self.k_f * self.omega_max ** 2

    @property
    def thrust_min(self) -> float:
        """Smallest collective thrust, N."""
        return 4.0 * self.k_f * self.omega_min ** 2


def mixer_matrix(k_f: float, k_tau: float, D: float) -> np.ndarray:
    """The 4×4 matrix K of eq. (44) with the corrected first row (+k_f)."""
    return np.array([
        [k_f, k_f, k_f, k_f],
        [0.0, -k_f * D, 0.0, k_f * D],
        [k_f * D, 0.0, -k_f * D, 0.0],
        [-k_tau, k_tau, -k_tau, k_tau],
    ])


@dataclass(frozen=True)
class MixResult:
    """omega (4,) rotor speeds rad/s; omega_sq (4,) ω̄² (rad²/s²); f, tau: the wrench
    actually produced (N, N·m FRD); saturated: whether the command had to be changed;
    omega_sq_unsat (4,): K⁻¹u before saturation (may be negative: infeasible)."""

    omega: np.ndarray
    omega_sq: np.ndarray
    f: float
    tau: np.ndarray
    saturated: bool
    omega_sq_unsat: np.ndarray


class Mixer:
    """Eq. (44) inverse with priority saturation. ``mix(f, tau) -> MixResult``."""

    def __init__(self, rotor: RotorParams):
        self.rotor = rotor
        self.K = mixer_matrix(rotor.k_f, rotor.k_tau, rotor.D)
        self.K_inv = np.linalg.inv(self.K)
        self.u_min = rotor.omega_min ** 2
        self.u_max = rotor.omega_max ** 2

    def wrench_from_omega_sq(self, omega_sq):
        """u = K ω̄² (eq. 44 forward): returns (f, tau)."""
        u = self.K @ np.asarray(omega_sq, dtype=float)
        return float(u[0]), u[1:].copy()

    def mix(self, f: float, tau) -> MixResult:
        """Rotor speeds for the wrench [f, τ] (eq. 44), saturated by priority."""
        Ki = self.K_inv
        u_cmd = np.array([f, tau[0], tau[1], tau[2]], dtype=float)
        if not math.isfinite(float(u_cmd.sum())):
            # NaN passes every comparison below and would reach the rotors
            name = 'f' if not math.isfinite(u_cmd[0]) else 'tau'
            raise ValueError(f'mixer: {name} must be finite, got f = {f}, tau = {list(tau)}')
        w_unsat = Ki @ u_cmd
        lo, hi = self.u_min, self.u_max
        if np.all(w_unsat >= lo) and np.all(w_unsat <= hi):
            w = w_unsat
            sat = False
        else:
            sat = True
            # Per-rotor contributions of each channel (columns of K⁻¹).
            c_f = Ki[:, 0] * f
            c_rp = Ki[:, 1] * tau[0] + Ki[:, 2] * tau[1]
            c_y = Ki[:, 3] * tau[2]
            # 1. roll/pitch must fit in the band by themselves.
            span = float(c_rp.max() - c_rp.min())
            if span > hi - lo:
                c_rp = c_rp * ((hi - lo) / span)
            # 2. collective: the common mode (all rotors equally) closest to the request.
            #    Ki[:,0] = 1/(4 k_f) for every rotor, so c_f is a uniform offset.
            base = float(c_f[0])
            base = min(max(base, lo - float(c_rp.min())), hi - float(c_rp.max()))
            w_rp = base + c_rp
            # 3. yaw: the largest fraction α ∈ [0, 1] that keeps every rotor in band.
            alpha = 1.0
            for i in range(4):
                if c_y[i] > 0.0:
                    alpha = min(alpha, (hi - w_rp[i]) / c_y[i])
                elif c_y[i] < 0.0:
                    alpha = min(alpha, (lo - w_rp[i]) / c_y[i])
            alpha = max(alpha, 0.0)
            w = np.clip(w_rp + alpha * c_y, lo, hi)  # clip only removes round-off
        u = self.K @ w
        return MixResult(omega=np.sqrt(w), omega_sq=w, f=float(u[0]), tau=u[1:].copy(),
                         saturated=sat, omega_sq_unsat=w_unsat)
