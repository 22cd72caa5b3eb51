"""Rotor mixing, paper §5.1, eq. (44), with saturation by priority, in its three forms.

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

The three forms, side by side, each tested equal to the reference
(test/test_laws_mixer.py): **reference** :class:`Mixer` (numpy), **fast scalar**
:class:`FastMixer` (floats; the controller-step target of 25 µs), **batch**
:class:`BatchMixer` (N vehicles, structure of arrays).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ['RotorParams', 'mixer_matrix', 'Mixer', 'MixResult', 'FastMixer', 'BatchMixer']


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


# ====================================================================== reference form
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


# ===================================================================== fast scalar form
_array = np.array
_sqrt = math.sqrt
_new = object.__new__


class FastMixer(Mixer):
    """:class:`Mixer` (eq. 44 inverse, saturation by priority) on floats;
    ``mix(f, tau) -> MixResult``, the same priorities: roll/pitch, thrust, yaw last."""

    def __init__(self, rotor):
        super().__init__(rotor)
        self._Ki = tuple(tuple(r) for r in self.K_inv.tolist())
        self._K16 = tuple(self.K.reshape(16).tolist())

    def mix(self, f: float, tau) -> MixResult:
        """Rotor speeds for the wrench [f, τ] (eq. 44), saturated by priority."""
        t0, t1, t2 = tau.tolist() if type(tau) is np.ndarray else (float(x) for x in tau)
        f = float(f)
        if not math.isfinite(f + t0 + t1 + t2):
            return super().mix(f, tau)  # raises the reference's ValueError naming f or tau
        return self.mix_floats(f, t0, t1, t2)

    def mix_floats(self, f, t0, t1, t2):
        """:meth:`mix` of finite floats f, τ."""
        (a0, a1, a2, a3), (b0, b1, b2, b3), (c0, c1, c2, c3), (d0, d1, d2, d3) = self._Ki
        lo, hi = self.u_min, self.u_max
        # K⁻¹u, rotor by rotor (rows of K⁻¹)
        u0 = a0 * f + a1 * t0 + a2 * t1 + a3 * t2
        u1 = b0 * f + b1 * t0 + b2 * t1 + b3 * t2
        u2 = c0 * f + c1 * t0 + c2 * t1 + c3 * t2
        u3 = d0 * f + d1 * t0 + d2 * t1 + d3 * t2
        if (lo <= u0 <= hi and lo <= u1 <= hi and lo <= u2 <= hi and lo <= u3 <= hi):
            w0, w1, w2, w3 = u0, u1, u2, u3
            sat = False
        else:
            sat = True
            # per-rotor contributions of each channel (columns of K⁻¹)
            rp0, rp1 = a1 * t0 + a2 * t1, b1 * t0 + b2 * t1
            rp2, rp3 = c1 * t0 + c2 * t1, d1 * t0 + d2 * t1
            cy0, cy1, cy2, cy3 = a3 * t2, b3 * t2, c3 * t2, d3 * t2
            # 1. roll/pitch must fit in the band by themselves
            rp_max, rp_min = max(rp0, rp1, rp2, rp3), min(rp0, rp1, rp2, rp3)
            span = rp_max - rp_min
            if span > hi - lo:
                k = (hi - lo) / span
                rp0, rp1, rp2, rp3 = rp0 * k, rp1 * k, rp2 * k, rp3 * k
                rp_max, rp_min = max(rp0, rp1, rp2, rp3), min(rp0, rp1, rp2, rp3)
            # 2. collective: the common mode closest to the request (K⁻¹[:,0] is uniform)
            base = min(max(a0 * f, lo - rp_min), hi - rp_max)
            w0, w1, w2, w3 = base + rp0, base + rp1, base + rp2, base + rp3
            # 3. yaw: the largest fraction α ∈ [0, 1] that keeps every rotor in band
            #    (written out rotor by rotor: a loop over tuples costs more than the math)
            alpha = 1.0
            if cy0 > 0.0:
                alpha = min(alpha, (hi - w0) / cy0)
            elif cy0 < 0.0:
                alpha = min(alpha, (lo - w0) / cy0)
            if cy1 > 0.0:
                alpha = min(alpha, (hi - w1) / cy1)
            elif cy1 < 0.0:
                alpha = min(alpha, (lo - w1) / cy1)
            if cy2 > 0.0:
                alpha = min(alpha, (hi - w2) / cy2)
            elif cy2 < 0.0:
                alpha = min(alpha, (lo - w2) / cy2)
            if cy3 > 0.0:
                alpha = min(alpha, (hi - w3) / cy3)
            elif cy3 < 0.0:
                alpha = min(alpha, (lo - w3) / cy3)
            if alpha < 0.0:
                alpha = 0.0
            # the clip (np.clip: min(max(x, lo), hi)) only removes round-off
            w0, w1, w2, w3 = w0 + alpha * cy0, w1 + alpha * cy1, w2 + alpha * cy2, w3 + alpha * cy3
            w0 = hi if w0 > hi else (lo if w0 < lo else w0)
            w1 = hi if w1 > hi else (lo if w1 < lo else w1)
            w2 = hi if w2 > hi else (lo if w2 < lo else w2)
            w3 = hi if w3 > hi else (lo if w3 < lo else w3)
        K = self._K16
        u = _array((u0, u1, u2, u3))
        res = _new(MixResult)  # frozen_instance, written out
        d = res.__dict__
        d['omega'] = _array((_sqrt(w0), _sqrt(w1), _sqrt(w2), _sqrt(w3)))
        d['omega_sq'] = u if not sat else _array((w0, w1, w2, w3))
        d['f'] = K[0] * w0 + K[1] * w1 + K[2] * w2 + K[3] * w3
        d['tau'] = _array((K[4] * w0 + K[5] * w1 + K[6] * w2 + K[7] * w3,
                           K[8] * w0 + K[9] * w1 + K[10] * w2 + K[11] * w3,
                           K[12] * w0 + K[13] * w1 + K[14] * w2 + K[15] * w3))
        d['saturated'] = sat
        d['omega_sq_unsat'] = u
        return res


# ========================================================================= batch kernel
class BatchMixer:
    """Eq. (44) inverse with the priority saturation of :meth:`Mixer.mix`, for N vehicles.

    ``mix(f (N,), tau (3,N)) -> (omega_sq (4,N), f_applied (N,), tau_applied (3,N),
    saturated (N,) bool)``, the rotor speeds squared and the wrench K ω̄² they give.
    """

    def __init__(self, rotor: RotorParams):
        ref = Mixer(rotor)
        self.K, self.Ki = ref.K, ref.K_inv
        self.u_lo, self.u_hi = ref.u_min, ref.u_max

    def mix(self, f, tau):
        """Rotor speeds squared for the wrenches [f, τ] of every vehicle (eq. 44)."""
        """Eq. (44) inverse with the priority saturation of Mixer.mix, every vehicle."""
        Ki, lo, hi = self.Ki, self.u_lo, self.u_hi
        u = np.concatenate((f[None], tau))
        w = Ki @ u
        sat = ~(np.all(w >= lo, axis=0) & np.all(w <= hi, axis=0))
        n_sat = int(np.count_nonzero(sat))
        if n_sat:
            # Few saturated vehicles: work on those only. Most (the usual case in a sweep
            # from random attitudes: 80-100 % of the vehicle-steps): work on all and
            # select at the end, which saves the gathers and the scatter.
            whole = 4 * n_sat > sat.size
            if whole:
                fs, ts = f, tau
            else:
                idx = np.flatnonzero(sat)
                fs, ts = f[idx], tau[:, idx]
            c_rp = Ki[:, 1, None] * ts[0]
            c_rp += Ki[:, 2, None] * ts[1]
            c_y = Ki[:, 3, None] * ts[2]
            rp_max, rp_min = c_rp.max(axis=0), c_rp.min(axis=0)
            span = rp_max - rp_min
            big = span > hi - lo
            if big.any():
                # × (hi − lo)/span where the span is too big, × 1 (exact) elsewhere: the
                # min picks exactly that, without a np.where on a mixed mask (~3× slower)
                with np.errstate(divide='ignore'):
                    c_rp *= np.minimum((hi - lo) / span, 1.0)
                rp_max, rp_min = c_rp.max(axis=0), c_rp.min(axis=0)
            base = Ki[0, 0] * fs
            base = np.minimum(np.maximum(base, lo - rp_min), hi - rp_max)
            w_rp = c_rp
            w_rp += base
            # yaw: the largest α ∈ [0, 1] that keeps every rotor in band; a rotor the yaw
            # does not move (c_y = 0) sets no limit
            with np.errstate(divide='ignore', invalid='ignore'):
                if lo >= 0.0:
                    # the bound hi where c_y > 0, else lo, as max(hi·[c_y > 0], lo): exact
                    # for 0 ≤ lo ≤ hi, and ~3× faster than np.where on a mixed-sign mask
                    lim = np.multiply(c_y > 0.0, hi)
                    np.maximum(lim, lo, out=lim)
                else:
                    lim = np.where(c_y > 0.0, hi, lo)
                lim -= w_rp
                lim /= c_y
            zero = c_y == 0.0
            if zero.any():
                lim[zero] = np.inf
            alpha = np.maximum(np.minimum(1.0, lim.min(axis=0)), 0.0)
            c_y *= alpha
            c_y += w_rp
            w_sat = np.clip(c_y, lo, hi, out=c_y)
            if whole:
                w = np.where(sat, w_sat, w)
            else:
                w = w.copy()
                w[:, idx] = w_sat
        ua = self.K @ w
        return w, ua[0], ua[1:], sat
