"""Position tracking and desired-attitude generation, paper §3.2–3.3, eq. (17)–(25).

Core frame: NED inertial (e3 down), FRD body; thrust f ≥ 0 along −b3, so the force the
rotors apply is −f R e3 and, at hover, φ̄_c = m g e3 points down, r3d = e3.

Pipeline of one step (``PositionController.update``):

1. φ̄_c = m g e3 + P b̃ + L_v ṽ − m a_d                                   eq. (17)
   (b̃ = b − b_d, ṽ = v − v_d; eq. 14 has a sign typo on v̇_d, NOTES item 2 — eq. 17 is
   right.) If ‖φ̄_c‖ > f_max it is scaled back to f_max along its own direction.
2. f = e3ᵀ Rᵀ φ̄_c, clamped to [f_min, f_max]                              eq. (18)
3. r3d = φ̄_c/‖φ̄_c‖                                                       eq. (19)
4. r2d = r3d × s_d/‖r3d × s_d‖, r1d = r2d × r3d, R_d = [r1d r2d r3d]       eq. (20)–(21)
   with s_d by Prop. 1 (eq. 22), Prop. 2 (eq. 25) or a desired heading (b1d as Lee et al.).
   Every choice vanishes somewhere on the sphere (NOTES items 4–5, hairy ball), so each has
   a fallback transverse vector and a hysteresis switch on ‖r3d × s_d‖ (our addition).
5. Ω_d, Ω̇_d either
   * ``'finite_difference'`` — the paper's Ω_d,k = log(R_d,k−1ᵀ R_d,k)^∨/h (eq. 45) and
     Ω̇_d,k = (Ω_d,k − Ω_d,k−1)/h (the paper is silent on Ω̇_d; NOTES item 9). We warm-start:
     Ω_d = Ω̇_d = 0 until two (resp. three) samples exist, which removes the Ω_d/h spike a
     cold start gives; or
   * ``'analytic'`` (default) — exact time derivatives of R_d(t) through φ̄̇_c, φ̄̈_c, which
     use the reference jerk and snap and the model acceleration a = g e3 − (f/m) R e3 and
     its derivative (Lee–Leok–McClamroch's construction). No lag, no spike.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .so3 import cross, log_so3, vee
from .types import AttitudeTarget, FlatOutput, RigidBodyState

__all__ = [
    'PositionGains', 'S_D_METHODS', 'OMEGA_D_METHODS', 'control_force', 'thrust_magnitude',
    'transverse_vector', 'desired_attitude', 'unit_vector_derivs', 'PositionController',
]

E1 = np.array([1.0, 0.0, 0.0])
E2 = np.array([0.0, 1.0, 0.0])
E3 = np.array([0.0, 0.0, 1.0])
ONES = np.array([1.0, 1.0, 1.0])

S_D_METHODS = ('prop1', 'prop2', 'heading', 'body')
OMEGA_D_METHODS = ('analytic', 'finite_difference')

# Prop. 2 as a linear map: s_d = A2 r3d (eq. 25); its fallback A2b r3d is orthogonal to
# r3d too and vanishes at ±(−1, 1, 1)/√3, 71° away from Prop. 2's zero ±(1, −1, 1)/√3.
A2 = np.array([[0.0, 1.0, 1.0], [-1.0, 0.0, 1.0], [-1.0, -1.0, 0.0]])
A2B = np.array([[0.0, 1.0, -1.0], [-1.0, 0.0, -1.0], [1.0, 1.0, 0.0]])


@dataclass(frozen=True)
class PositionGains:
    """Gains and choices of the position / thrust-direction stage.

    P, L_v : (3, 3) positive definite gains of eq. (17), N/m and N·s/m.
    f_min, f_max : thrust limits, N (what the rotors can give; f_max may be inf).
    s_d_method : 'prop1' (eq. 22), 'prop2' (eq. 25), 'heading' (b1d from the yaw) or
        'body' (the vehicle's current heading, our addition: see body_transverse_vector).
    mu : μ of Prop. 1 (> 3), dimensionless (not given by the paper; NOTES item 8 → 4).
    s_d_switch : switch to the fallback s_d when ‖r3d × s_d‖ drops below this.
    s_d_return : return to the primary s_d when its ‖r3d × s_d‖ exceeds this (> switch).
    omega_d_method : 'analytic' or 'finite_difference' (module docstring, step 5).
    default_yaw : heading (NED, rad) used by 'heading' when the reference has none.
    """

    P: tuple = ((38.0, 0.0, 0.0), (0.0, 38.0, 0.0), (0.0, 0.0, 38.0))
    L_v: tuple = ((25.0, 0.0, 0.0), (0.0, 25.0, 0.0), (0.0, 0.0, 25.0))
    f_min: float = 0.0
    f_max: float = math.inf
    s_d_method: str = 'prop1'
    mu: float = 4.0
    s_d_switch: float = 0.2
    s_d_return: float = 0.4
    omega_d_method: str = 'analytic'
    default_yaw: float = 0.0


def control_force(m: float, g: float, P, L_v, b_tilde, v_tilde, a_d) -> np.ndarray:
    """φ̄_c = m g e3 + P b̃ + L_v ṽ − m a_d, eq. (17). (3,), N, NED."""
    return m * g * E3 + P @ b_tilde + L_v @ v_tilde - m * a_d


def thrust_magnitude(phi_c, R, f_min: float, f_max: float) -> float:
    """f = e3ᵀ Rᵀ φ̄_c (eq. 18) = (R e3)·φ̄_c, clamped to [f_min, f_max]. N."""
    f = R[0][2] * phi_c[0] + R[1][2] * phi_c[1] + R[2][2] * phi_c[2]
    return min(max(f, f_min), f_max)


def unit_vector_derivs(u, du, ddu):
    """r = u/‖u‖ and its first two time derivatives given u, u̇, ü."""
    n = math.sqrt(float(u @ u))
    r = u / n
    dn = float(r @ du)
    dr = (du - r * dn) / n
    ddn = float(dr @ du + r @ ddu)
    ddr = (ddu - 2.0 * dr * dn - r * ddn) / n
    return r, dr, ddr


def transverse_vector(method: str, branch: int, r3, dr3, ddr3, mu: float,
                      yaw: float, yaw_rate: float, yaw_acc: float):
    """s_d and its first two derivatives for a method and branch (0 primary, 1 fallback).

    * 'prop1', eq. (22): s_d = 𝟙 × r3d + μ e1; fallback 𝟙 × r3d + μ e2.
    * 'prop2', eq. (25): s_d = A2 r3d; fallback A2b r3d (see the constants above).
    * 'heading': s_d = b1d = (cos ψ, sin ψ, 0); fallback b2d = (−sin ψ, cos ψ, 0).
    * 'body': use :func:`body_transverse_vector` (needs the vehicle state).
    """
    if method == 'prop1':
        e = E1 if branch == 0 else E2
        return cross(ONES, r3) + mu * e, cross(ONES, dr3), cross(ONES, ddr3)
    if method == 'prop2':
        A = A2 if branch == 0 else A2B
        return A @ r3, A @ dr3, A @ ddr3
    if method == 'heading':
        psi = yaw if branch == 0 else yaw + 0.5 * math.pi
        c, s = math.cos(psi), math.sin(psi)
        b1 = np.array([c, s, 0.0])
        b1p = np.array([-s, c, 0.0])  # ∂b1/∂ψ
        return b1, b1p * yaw_rate, b1p * yaw_acc - b1 * (yaw_rate * yaw_rate)
    raise ValueError(f's_d_method must be one of {S_D_METHODS}, got {method!r}')


def body_transverse_vector(branch: int, R, Omega):
    """s_d = R e1 (fallback R e2): the vehicle's own current heading ("yaw-free").

    Our addition (NOTES item 14). R_d then keeps the yaw the vehicle has and only the
    thrust direction is commanded, so the attitude law asks for almost no yaw torque —
    what a quadrotor, whose yaw authority is ~400× weaker than roll/pitch, can follow.
    Derivatives along the body motion: ṡ = R(Ω × e), s̈ = R(Ω × (Ω × e)) with Ω̇ taken as 0
    (Ω̇ depends on the torque being computed).
    """
    e = E1 if branch == 0 else E2
    we = cross(Omega, e)
    return R @ e, R @ we, R @ cross(Omega, we)


def _cross_norm_derivs(r3, dr3, ddr3, s, ds, dds):
    """r2 = (r3 × s)/‖r3 × s‖ with derivatives, and ‖r3 × s‖."""
    c = cross(r3, s)
    dc = cross(dr3, s) + cross(r3, ds)
    ddc = cross(ddr3, s) + 2.0 * cross(dr3, ds) + cross(r3, dds)
    nrm = math.sqrt(float(c @ c))
    r2, dr2, ddr2 = unit_vector_derivs(c, dc, ddc)
    return r2, dr2, ddr2, nrm


def desired_attitude(r3, dr3, ddr3, s, ds, dds):
    """R_d, Ṙ_d, R̈_d from eq. (20)–(21): r2d = r3d × s_d/‖·‖, r1d = r2d × r3d."""
    r2, dr2, ddr2, _ = _cross_norm_derivs(r3, dr3, ddr3, s, ds, dds)
    r1 = cross(r2, r3)
    dr1 = cross(dr2, r3) + cross(r2, dr3)
    ddr1 = cross(ddr2, r3) + 2.0 * cross(dr2, dr3) + cross(r2, ddr3)
    R_d = np.column_stack((r1, r2, r3))
    dR_d = np.column_stack((dr1, dr2, dr3))
    ddR_d = np.column_stack((ddr1, ddr2, ddr3))
    return R_d, dR_d, ddR_d


def _raise_non_finite(state: RigidBodyState, ref: FlatOutput):
    """Raise ValueError naming the first non-finite input field (state or reference)."""
    state.check_finite('state')
    for name in ('b', 'v', 'a', 'j', 's'):
        val = np.asarray(getattr(ref, name), dtype=float)
        if not np.all(np.isfinite(val)):
            raise ValueError(f'ref.{name} must be finite, got {val.tolist()}')
    for name in ('t', 'yaw', 'yaw_rate', 'yaw_acc'):
        val = getattr(ref, name)
        if val is not None and not math.isfinite(val):
            raise ValueError(f'ref.{name} must be finite, got {val}')
    raise ValueError('position stage: non-finite output from finite inputs (overflow?)')


class PositionController:
    """Stateful stage: ``update(state, ref) -> AttitudeTarget``.

    Parameters: mass m (kg), gravity g (m/s²), gains :class:`PositionGains`, step h (s,
    used by the finite-difference Ω_d only). State kept between calls: the active s_d
    branch (hysteresis), and for 'finite_difference' the previous R_d and Ω_d. Call
    :meth:`reset` on a simulation reset (time jumping backwards resets automatically).
    """

    def __init__(self, mass: float, g: float, gains: PositionGains, h: float):
        if gains.s_d_method not in S_D_METHODS:
            raise ValueError(f's_d_method must be one of {S_D_METHODS}, got {gains.s_d_method!r}')
        if gains.omega_d_method not in OMEGA_D_METHODS:
            raise ValueError(
                f'omega_d_method must be one of {OMEGA_D_METHODS}, got {gains.omega_d_method!r}')
        self.m = float(mass)
        self.g = float(g)
        self.gains = gains
        self.h = float(h)
        self.P = np.asarray(gains.P, dtype=float)
        self.L_v = np.asarray(gains.L_v, dtype=float)
        self.reset()

    def reset(self) -> None:
        """Forget the s_d branch and the finite-difference history."""
        self.branch = 0
        self._prev_R_d = None
        self._prev_Omega_d = None
        self._prev_t = -math.inf
        self.switches = 0

    # -- s_d selection with hysteresis (our addition; NOTES items 4–5) -----------------
    def _select_branch(self, r3, dr3, ddr3, yaw, yaw_rate, yaw_acc, state=None):
        gm = self.gains
        cand = {}
        for b in (0, 1):
            if gm.s_d_method == 'body':
                s, ds, dds = body_transverse_vector(b, state.R, state.Omega)
            else:
                s, ds, dds = transverse_vector(gm.s_d_method, b, r3, dr3, ddr3, gm.mu,
                                               yaw, yaw_rate, yaw_acc)
            c = cross(r3, s)
            cand[b] = (s, ds, dds, math.sqrt(float(c @ c)))
        n0, n1 = cand[0][3], cand[1][3]
        if self.branch == 0 and n0 < gm.s_d_switch and n1 > n0:
            self.branch, self.switches = 1, self.switches + 1
        elif self.branch == 1 and (n0 > gm.s_d_return or n1 < gm.s_d_switch and n0 > n1):
            self.branch, self.switches = 0, self.switches + 1
        return cand[self.branch][:3]

    def update(self, state: RigidBodyState, ref: FlatOutput) -> AttitudeTarget:
        """One step of eq. (17)–(21) plus Ω_d, Ω̇_d. See the module docstring."""
        gm = self.gains
        t = float(state.t)
        if t < self._prev_t:  # simulation reset: finite differences would spike
            self.reset()
        R, m, g = state.R, self.m, self.g
        b_t = state.b - ref.b
        v_t = state.v - ref.v
        phi = control_force(m, g, self.P, self.L_v, b_t, v_t, ref.a)
        n_phi = math.sqrt(float(phi @ phi))
        if not math.isfinite(n_phi):  # else NaN would fall through to the φ̄_c = 0 branch
            _raise_non_finite(state, ref)
        if n_phi > gm.f_max:
            phi = phi * (gm.f_max / n_phi)
            n_phi = gm.f_max
        if not n_phi > 1e-9:
            # φ̄_c = 0 leaves r3d undefined (eq. 19): keep the hover direction.
            phi = 1e-9 * E3
        f = thrust_magnitude(phi, R, gm.f_min, gm.f_max)

        yaw = gm.default_yaw if ref.yaw is None else float(ref.yaw)
        yaw_rate = 0.0 if ref.yaw is None else float(ref.yaw_rate)
        yaw_acc = 0.0 if ref.yaw is None else float(ref.yaw_acc)

        if gm.omega_d_method == 'analytic':
            # φ̄̇_c and φ̄̈_c along the model a = g e3 − (f/m) R e3 (our derivation).
            r3b = R[:, 2]
            a = g * E3 - (f / m) * r3b
            dphi = self.P @ v_t + self.L_v @ (a - ref.a) - m * ref.j
            if gm.f_min < f < gm.f_max:
                df = float(r3b @ dphi) + float(phi @ (R @ cross(state.Omega, E3)))
            else:
                df = 0.0
            da = -(df * r3b + f * (R @ cross(state.Omega, E3))) / m
            ddphi = self.P @ (a - ref.a) + self.L_v @ (da - ref.j) - m * ref.s
            r3, dr3, ddr3 = unit_vector_derivs(phi, dphi, ddphi)
        else:
            r3 = phi / math.sqrt(float(phi @ phi))
            dr3 = ddr3 = np.zeros(3)

        s, ds, dds = self._select_branch(r3, dr3, ddr3, yaw, yaw_rate, yaw_acc, state)
        R_d, dR_d, ddR_d = desired_attitude(r3, dr3, ddr3, s, ds, dds)

        if gm.omega_d_method == 'analytic':
            W = R_d.T @ dR_d                 # Ω_d^ = R_dᵀ Ṙ_d
            Omega_d = vee(0.5 * (W - W.T))
            dW = R_d.T @ ddR_d - W @ W       # Ω̇_d^ = R_dᵀ R̈_d − Ω_d^ Ω_d^
            dOmega_d = vee(0.5 * (dW - dW.T))
        else:
            Omega_d, dOmega_d = self._finite_difference(R_d)
        if not math.isfinite(f + float(R_d.sum() + Omega_d.sum() + dOmega_d.sum())):
            _raise_non_finite(state, ref)
        self._prev_t = t
        return AttitudeTarget(R_d=R_d, Omega_d=Omega_d, dOmega_d=dOmega_d, phi_c=phi,
                              f=f, t=t, s_d_branch=self.branch)

    def _finite_difference(self, R_d):
        """Ω_d,k = log(R_d,k−1ᵀ R_d,k)/h (eq. 45), Ω̇_d,k = (Ω_d,k − Ω_d,k−1)/h, warm start."""
        if self._prev_R_d is None:
            Omega_d = np.zeros(3)
            dOmega_d = np.zeros(3)
        else:
            Omega_d = log_so3(self._prev_R_d.T @ R_d) / self.h
            if self._prev_Omega_d is None:
                dOmega_d = np.zeros(3)
            else:
                dOmega_d = (Omega_d - self._prev_Omega_d) / self.h
            self._prev_Omega_d = Omega_d
        self._prev_R_d = R_d
        return Omega_d, dOmega_d
