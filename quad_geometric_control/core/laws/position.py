"""The position / thrust-direction law, paper §3.2–3.3, eq. (17)–(25), in its three forms.

Core frame: NED inertial (e3 down), FRD body; thrust f ≥ 0 along −b3, so the force the
rotors apply is −f R e3 and, at hover, φ̄_c = m g e3 points down, r3d = e3.

One step of the law (:meth:`PositionController.update`):

1. φ̄_c = m g e3 + P b̃ + L_v ṽ − m a_d − D v_d                            eq. (17)
   (b̃ = b − b_d, ṽ = v − v_d; eq. 14 has a sign typo on v̇_d, NOTES item 2 — eq. 17 is
   right.) If ‖φ̄_c‖ > f_max it is scaled back to f_max along its own direction.
   −D v_d is our addition (``PositionGains.drag``, 0 = the paper's eq. 17): the feed-forward
   of a linear air drag −D v on the vehicle (``vehicle.linear_drag``; PX4's SIH has one).
   With m v̇ = m g e3 − f R e3 − D v the error dynamics become m b̃̈ = −P b̃ − (L_v + D) ṽ:
   eq. (17)'s with a larger damping, and no steady lag b̃ = −P⁻¹ D v_d along a path
   (0.17 m at 1.5 m/s with D = 4.34 N·s/m, P = 38 N/m). v_d rather than v: the
   estimate's noise and bias do not enter through D.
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
     use the reference jerk and snap and the model acceleration a = g e3 − (f/m) R e3
     − (D/m) v and its derivative (Lee–Leok–McClamroch's construction). No lag, no spike.

The three forms, side by side, each tested equal to the reference
(test/test_laws_position.py):

* **reference** — :class:`PositionController` and its functions: the equations above on
  numpy 3-vectors, any positive definite P, L_v;
* **fast scalar** — :class:`FastPositionController`: the same steps on Python floats
  (~0.5–2 µs per tiny numpy operation add up: the reference step costs several times the
  controller-step target of 25 µs); diagonal P, L_v (what the configuration gives);
* **batch** — :class:`BatchPositionLaw`: N vehicles as structure of arrays (core/soa.py),
  per-vehicle hysteresis and finite-difference history; diagonal P, L_v.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..so3 import cross, log_so3, log_so3_elements, vee
from ..soa import Scratch, cross_into, diagonal_of, dot, matTmat, rotation_log_soa
from ..types import AttitudeTarget, FlatOutput, RigidBodyState, resolve_heading, with_heading

__all__ = [
    'PositionGains', 'S_D_METHODS', 'OMEGA_D_METHODS', 'control_force', 'thrust_magnitude',
    'transverse_vector', 'body_transverse_vector', 'desired_attitude', 'unit_vector_derivs',
    'PositionController', 'FastPositionController', 'BatchPositionLaw',
]

# ====================================================================== reference form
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
    drag : D, N·s/m, the linear drag fed forward (−D v_d in eq. 17, −(D/m) v in the model
        acceleration); 0 = the paper's law (module docstring, step 1).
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
    drag: float = 0.0


def control_force(m: float, g: float, P, L_v, b_tilde, v_tilde, a_d, drag: float = 0.0,
                  v_d=None) -> np.ndarray:
    """φ̄_c = m g e3 + P b̃ + L_v ṽ − m a_d − D v_d, eq. (17) (−D v_d our addition, module
    docstring). (3,), N, NED."""
    phi = m * g * E3 + P @ b_tilde + L_v @ v_tilde - m * a_d
    return phi if drag == 0.0 else phi - drag * v_d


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


def _check_methods(gains: PositionGains) -> None:
    if gains.s_d_method not in S_D_METHODS:
        raise ValueError(f's_d_method must be one of {S_D_METHODS}, got {gains.s_d_method!r}')
    if gains.omega_d_method not in OMEGA_D_METHODS:
        raise ValueError(
            f'omega_d_method must be one of {OMEGA_D_METHODS}, got {gains.omega_d_method!r}')
    if not (math.isfinite(gains.drag) and gains.drag >= 0.0):
        raise ValueError(f'drag must be >= 0 and finite (N s/m), got {gains.drag!r}')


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
        _check_methods(gains)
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
        D = gm.drag
        phi = control_force(m, g, self.P, self.L_v, b_t, v_t, ref.a, D, ref.v)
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

        yaw, yaw_rate, yaw_acc = resolve_heading(ref.yaw, ref.yaw_rate, ref.yaw_acc,
                                                 gm.default_yaw)

        if gm.omega_d_method == 'analytic':
            # φ̄̇_c and φ̄̈_c along the model a = g e3 − (f/m) R e3 − (D/m) v (our
            # derivation; the drag terms vanish with D = 0)
            r3b = R[:, 2]
            a = g * E3 - (f / m) * r3b
            if D:
                a = a - (D / m) * state.v
            dphi = self.P @ v_t + self.L_v @ (a - ref.a) - m * ref.j
            if D:
                dphi = dphi - D * ref.a
            if gm.f_min < f < gm.f_max:
                df = float(r3b @ dphi) + float(phi @ (R @ cross(state.Omega, E3)))
            else:
                df = 0.0
            da = -(df * r3b + f * (R @ cross(state.Omega, E3))) / m
            if D:
                da = da - (D / m) * a
            ddphi = self.P @ (a - ref.a) + self.L_v @ (da - ref.j) - m * ref.s
            if D:
                ddphi = ddphi - D * ref.j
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


# ===================================================================== fast scalar form
_array = np.array
_sqrt = math.sqrt
_HALF_PI = 0.5 * math.pi
_new = object.__new__
# s_d method codes (string compares in the hot loop cost more than the arithmetic)
_PROP1, _PROP2, _HEADING, _BODY = 0, 1, 2, 3
_METHOD_CODE = {'prop1': _PROP1, 'prop2': _PROP2, 'heading': _HEADING, 'body': _BODY}


def _gain_sum(P, L):
    """The function (x, y, c) ↦ (c e3 + P x) + L y on floats, for the diagonal gains P, L
    of eq. (17) ((3,) diagonals). Every use of P and L_v in eq. (17) and its derivatives
    has this form (c = m g in φ̄_c, 0 in its derivatives), summed in the reference's order:
    the off-diagonal zeros of the reference's full products add exactly 0."""
    p0, p1, p2 = (float(x) for x in P)
    l0, l1, l2 = (float(x) for x in L)

    def pxly(x0, x1, x2, y0, y1, y2, c=0.0):
        return p0 * x0 + l0 * y0, p1 * x1 + l1 * y1, (c + p2 * x2) + l2 * y2
    return pxly


def _unit_derivs(n, u0, u1, u2, du0, du1, du2, dd0, dd1, dd2):
    """r = u/‖u‖ and ṙ, r̈ from u, u̇, ü and n = ‖u‖ (:func:`unit_vector_derivs`),
    as 9 floats."""
    r0, r1, r2 = u0 / n, u1 / n, u2 / n
    dn = r0 * du0 + r1 * du1 + r2 * du2
    q0, q1, q2 = (du0 - r0 * dn) / n, (du1 - r1 * dn) / n, (du2 - r2 * dn) / n
    ddn = (q0 * du0 + q1 * du1 + q2 * du2) + (r0 * dd0 + r1 * dd1 + r2 * dd2)
    return (r0, r1, r2, q0, q1, q2,
            (dd0 - 2.0 * q0 * dn - r0 * ddn) / n,
            (dd1 - 2.0 * q1 * dn - r1 * ddn) / n,
            (dd2 - 2.0 * q2 * dn - r2 * ddn) / n)


def _transverse(code, branch, r0, r1, r2, mu, cpsi, spsi):
    """s_d (eq. 22 / 25 / heading; 'body' passes R e1 or R e2 as (cpsi, spsi, mu)) for one
    branch, without derivatives."""
    if code == _PROP1:   # 𝟙 × r3d + μ e1 (fallback μ e2)
        if branch == 0:
            return r2 - r1 + mu, r0 - r2, r1 - r0
        return r2 - r1, r0 - r2 + mu, r1 - r0
    if code == _PROP2:   # A2 r3d (fallback A2b r3d), A2, A2B above
        if branch == 0:
            return r1 + r2, -r0 + r2, -r0 - r1
        return r1 - r2, -r0 - r2, r0 + r1
    if code == _BODY:
        return cpsi, spsi, mu
    return cpsi, spsi, 0.0   # b1d(ψ) (fallback: ψ + π/2)



class FastPositionController(PositionController):
    """:class:`PositionController` (eq. 17–21, Ω_d, Ω̇_d) on floats; same contract and state.

    ``update(state, ref) -> AttitudeTarget``. Parameters as the reference: mass m (kg),
    g (m/s²), :class:`PositionGains`, step h (s). The gains are read once, here (the
    reference reads ``self.gains`` on every call): build a new controller to change them.
    P and L_v must be diagonal (ValueError otherwise; the reference takes any).
    """

    def __init__(self, mass: float, g: float, gains, h: float):
        super().__init__(mass, g, gains, h)
        # everything update() reads, in one tuple (attribute look-ups add up at this size)
        self._consts = (self.m, self.g, float(gains.f_min), float(gains.f_max),
                        float(gains.default_yaw), float(gains.mu), float(gains.s_d_switch),
                        float(gains.s_d_return), _METHOD_CODE[gains.s_d_method],
                        gains.omega_d_method == 'analytic',
                        _gain_sum(diagonal_of(self.P, 'P', 'FastPositionController'),
                                  diagonal_of(self.L_v, 'L_v', 'FastPositionController')),
                        float(gains.drag))

    def reset(self) -> None:
        super().reset()
        self._prev_R9 = None  # previous R_d as nine floats (finite difference)
        self._prev_W = None   # previous Ω_d as three floats

    def update(self, state: RigidBodyState, ref: FlatOutput) -> AttitudeTarget:
        """One step of eq. (17)–(21) plus Ω_d, Ω̇_d (as PositionController.update)."""
        try:
            return self.update_floats(state, ref, None)[0]
        except (ZeroDivisionError, OverflowError):
            # numpy would give inf/NaN here and the reference's final check would raise;
            # Python floats raise instead — turn it into the reference's error
            _raise_non_finite(state, ref)

    def update_floats(self, state, ref, rf):
        """(target, floats): the target, and for the fused step
        (:meth:`closed_loop.FastStages.control`) R row-major, Ω, R_d row-major, Ω_d, Ω̇_d as
        floats (29). ``rf``: the reference as floats, (b, v, a, j, s, yaw, yaw rate, yaw
        acceleration), 18 of them, or None to read them from ``ref``."""
        (m, g, f_min, f_max, default_yaw, mu, s_d_switch, s_d_return, code, analytic,
         pxly, D) = self._consts
        t = float(state.t)
        if t < self._prev_t:  # simulation reset: finite differences would spike
            self.reset()
        R9s = (r00, r01, r02, r10, r11, r12, r20, r21, r22) = state.R.ravel().tolist()
        x0, x1, x2 = state.b.tolist()
        v0, v1, v2 = state.v.tolist()
        w0, w1, w2 = state.Omega.tolist()
        if rf is None:
            d0, d1, d2 = ref.b.tolist()
            bt0, bt1, bt2 = x0 - d0, x1 - d1, x2 - d2
            vd0, vd1, vd2 = ref.v.tolist()
            vt0, vt1, vt2 = v0 - vd0, v1 - vd1, v2 - vd2
            ad0, ad1, ad2 = ref.a.tolist()
            if analytic:
                j0, j1, j2 = ref.j.tolist()
                s0, s1, s2 = ref.s.tolist()
            yaw, yaw_rate, yaw_acc = resolve_heading(ref.yaw, ref.yaw_rate, ref.yaw_acc,
                                                     default_yaw)
        else:
            (d0, d1, d2, vd0, vd1, vd2, ad0, ad1, ad2, j0, j1, j2, s0, s1, s2,
             yaw, yaw_rate, yaw_acc) = rf
            bt0, bt1, bt2 = x0 - d0, x1 - d1, x2 - d2
            vt0, vt1, vt2 = v0 - vd0, v1 - vd1, v2 - vd2

        # eq. (17): φ̄_c = m g e3 + P b̃ + L_v ṽ − m a_d (− D v_d, our addition)
        pl0, pl1, pl2 = pxly(bt0, bt1, bt2, vt0, vt1, vt2, m * g)
        p0 = pl0 - m * ad0
        p1 = pl1 - m * ad1
        p2 = pl2 - m * ad2
        if D:
            p0, p1, p2 = p0 - D * vd0, p1 - D * vd1, p2 - D * vd2
        n_phi = _sqrt(p0 * p0 + p1 * p1 + p2 * p2)
        n_u = n_phi  # ‖φ̄_c‖ of the φ̄_c that r3d normalises (eq. 19)
        if not math.isfinite(n_phi):  # else NaN would fall through to the φ̄_c = 0 branch
            _raise_non_finite(state, ref)
        if n_phi > f_max:
            k = f_max / n_phi
            p0, p1, p2 = p0 * k, p1 * k, p2 * k
            n_phi = f_max
            n_u = _sqrt(p0 * p0 + p1 * p1 + p2 * p2)
        if not n_phi > 1e-9:
            # φ̄_c = 0 leaves r3d undefined (eq. 19): keep the hover direction.
            p0, p1, p2 = 0.0, 0.0, 1e-9
            n_u = 1e-9
        # eq. (18): f = (R e3)·φ̄_c, clamped
        f = min(max(r02 * p0 + r12 * p1 + r22 * p2, f_min), f_max)

        if analytic:
            # φ̄̇_c and φ̄̈_c along the model a = g e3 − (f/m) R e3 − (D/m) v (our derivation).
            fm = f / m
            a0, a1, a2 = -fm * r02, -fm * r12, g - fm * r22
            if D:
                dm = D / m
                a0, a1, a2 = a0 - dm * v0, a1 - dm * v1, a2 - dm * v2
            e0, e1, e2 = a0 - ad0, a1 - ad1, a2 - ad2   # a − a_d
            pl0, pl1, pl2 = pxly(vt0, vt1, vt2, e0, e1, e2)
            dp0 = pl0 - m * j0
            dp1 = pl1 - m * j1
            dp2 = pl2 - m * j2
            if D:
                dp0, dp1, dp2 = dp0 - D * ad0, dp1 - D * ad1, dp2 - D * ad2
            # R (Ω × e3) = R (Ω1, −Ω0, 0)
            c0 = r00 * w1 - r01 * w0
            c1 = r10 * w1 - r11 * w0
            c2 = r20 * w1 - r21 * w0
            if f_min < f < f_max:
                df = (r02 * dp0 + r12 * dp1 + r22 * dp2) + (p0 * c0 + p1 * c1 + p2 * c2)
            else:
                df = 0.0
            da0 = -(df * r02 + f * c0) / m
            da1 = -(df * r12 + f * c1) / m
            da2 = -(df * r22 + f * c2) / m
            if D:
                da0, da1, da2 = da0 - dm * a0, da1 - dm * a1, da2 - dm * a2
            pl0, pl1, pl2 = pxly(e0, e1, e2, da0 - j0, da1 - j1, da2 - j2)
            pl0, pl1, pl2 = pl0 - m * s0, pl1 - m * s1, pl2 - m * s2
            if D:
                pl0, pl1, pl2 = pl0 - D * j0, pl1 - D * j1, pl2 - D * j2
            (u0, u1, u2, du0, du1, du2, dd0, dd1, dd2) = _unit_derivs(
                n_u, p0, p1, p2, dp0, dp1, dp2, pl0, pl1, pl2)
        else:
            u0, u1, u2 = p0 / n_u, p1 / n_u, p2 / n_u
            du0 = du1 = du2 = dd0 = dd1 = dd2 = 0.0

        # s_d with hysteresis on ‖r3d × s_d‖ (our addition; NOTES items 4–5)
        mu_a = mu_b = mu
        if code == _HEADING:
            c_a, s_a = math.cos(yaw), math.sin(yaw)
            c_b, s_b = math.cos(yaw + _HALF_PI), math.sin(yaw + _HALF_PI)
        elif code == _BODY:  # s_d = R e1, fallback R e2 (body_transverse_vector)
            c_a, s_a, mu_a = r00, r10, r20
            c_b, s_b, mu_b = r01, r11, r21
        else:
            c_a = s_a = c_b = s_b = 0.0
        qa = q0, q1, q2 = _transverse(code, 0, u0, u1, u2, mu_a, c_a, s_a)
        y0, y1, y2 = u1 * q2 - u2 * q1, u2 * q0 - u0 * q2, u0 * q1 - u1 * q0
        n0 = _sqrt(y0 * y0 + y1 * y1 + y2 * y2)
        q0, q1, q2 = _transverse(code, 1, u0, u1, u2, mu_b, c_b, s_b)
        ya = y0, y1, y2
        y0, y1, y2 = u1 * q2 - u2 * q1, u2 * q0 - u0 * q2, u0 * q1 - u1 * q0
        n1 = _sqrt(y0 * y0 + y1 * y1 + y2 * y2)
        branch = self.branch
        if branch == 0 and n0 < s_d_switch and n1 > n0:
            branch = 1
            self.branch, self.switches = branch, self.switches + 1
        elif branch == 1 and (n0 > s_d_return or n1 < s_d_switch and n0 > n1):
            branch = 0
            self.branch, self.switches = branch, self.switches + 1
        if branch == 0:  # (q, y) = (s_d, r3d × s_d) of the active branch
            (q0, q1, q2), (y0, y1, y2) = qa, ya
            cs, sn = c_a, s_a
        else:
            cs, sn = c_b, s_b

        if not analytic:
            # eq. (20)–(21) without derivatives: the finite difference needs R_d only
            n = _sqrt(y0 * y0 + y1 * y1 + y2 * y2)
            h0, h1, h2 = y0 / n, y1 / n, y2 / n                     # r2d
            g0, g1, g2 = h1 * u2 - h2 * u1, h2 * u0 - h0 * u2, h0 * u1 - h1 * u0   # r1d
            R9 = (g0, h0, u0, g1, h1, u1, g2, h2, u2)
            W0, W1, W2, X0, X1, X2 = self._finite_difference9(R9)
        else:
            # ṡ_d, s̈_d of the active branch
            if code == _PROP1:
                ds0, ds1, ds2 = du2 - du1, du0 - du2, du1 - du0
                es0, es1, es2 = dd2 - dd1, dd0 - dd2, dd1 - dd0
            elif code == _PROP2:
                if branch == 0:
                    ds0, ds1, ds2 = du1 + du2, -du0 + du2, -du0 - du1
                    es0, es1, es2 = dd1 + dd2, -dd0 + dd2, -dd0 - dd1
                else:
                    ds0, ds1, ds2 = du1 - du2, -du0 - du2, du0 + du1
                    es0, es1, es2 = dd1 - dd2, -dd0 - dd2, dd0 + dd1
            elif code == _BODY:
                # ṡ = R(Ω × e), s̈ = R(Ω × (Ω × e)), e = e1 or e2 (body_transverse_vector)
                if branch == 0:
                    m0, m1, m2 = 0.0, w2, -w1         # Ω × e1
                else:
                    m0, m1, m2 = -w2, 0.0, w0         # Ω × e2
                n0, n1, n2 = w1 * m2 - w2 * m1, w2 * m0 - w0 * m2, w0 * m1 - w1 * m0
                ds0 = r00 * m0 + r01 * m1 + r02 * m2
                ds1 = r10 * m0 + r11 * m1 + r12 * m2
                ds2 = r20 * m0 + r21 * m1 + r22 * m2
                es0 = r00 * n0 + r01 * n1 + r02 * n2
                es1 = r10 * n0 + r11 * n1 + r12 * n2
                es2 = r20 * n0 + r21 * n1 + r22 * n2
            else:  # b1d' = (−sin ψ, cos ψ, 0)
                ds0, ds1, ds2 = -sn * yaw_rate, cs * yaw_rate, 0.0 * yaw_rate
                yr2 = yaw_rate * yaw_rate
                es0 = -sn * yaw_acc - cs * yr2
                es1 = cs * yaw_acc - sn * yr2
                es2 = 0.0 * yaw_acc - 0.0 * yr2
            # eq. (20): c = r3d × s_d (y, above) and its derivatives, r2d = c/‖c‖
            dy0 = (du1 * q2 - du2 * q1) + (u1 * ds2 - u2 * ds1)
            dy1 = (du2 * q0 - du0 * q2) + (u2 * ds0 - u0 * ds2)
            dy2 = (du0 * q1 - du1 * q0) + (u0 * ds1 - u1 * ds0)
            ey0 = (dd1 * q2 - dd2 * q1) + 2.0 * (du1 * ds2 - du2 * ds1) + (u1 * es2 - u2 * es1)
            ey1 = (dd2 * q0 - dd0 * q2) + 2.0 * (du2 * ds0 - du0 * ds2) + (u2 * es0 - u0 * es2)
            ey2 = (dd0 * q1 - dd1 * q0) + 2.0 * (du0 * ds1 - du1 * ds0) + (u0 * es1 - u1 * es0)
            (h0, h1, h2, dh0, dh1, dh2, eh0, eh1, eh2) = _unit_derivs(
                _sqrt(y0 * y0 + y1 * y1 + y2 * y2), y0, y1, y2, dy0, dy1, dy2, ey0, ey1, ey2)
            # eq. (21): r1d = r2d × r3d and its derivatives
            g0, g1, g2 = h1 * u2 - h2 * u1, h2 * u0 - h0 * u2, h0 * u1 - h1 * u0
            dg0 = (dh1 * u2 - dh2 * u1) + (h1 * du2 - h2 * du1)
            dg1 = (dh2 * u0 - dh0 * u2) + (h2 * du0 - h0 * du2)
            dg2 = (dh0 * u1 - dh1 * u0) + (h0 * du1 - h1 * du0)
            eg0 = (eh1 * u2 - eh2 * u1) + 2.0 * (dh1 * du2 - dh2 * du1) + (h1 * dd2 - h2 * dd1)
            eg1 = (eh2 * u0 - eh0 * u2) + 2.0 * (dh2 * du0 - dh0 * du2) + (h2 * dd0 - h0 * dd2)
            eg2 = (eh0 * u1 - eh1 * u0) + 2.0 * (dh0 * du1 - dh1 * du0) + (h0 * dd1 - h1 * dd0)
            R9 = (g0, h0, u0, g1, h1, u1, g2, h2, u2)
            # Ω_d^ = skew part of W = R_dᵀ Ṙ_d (columns r1d, r2d, r3d: W_ij = col_i · ċol_j);
            # only the off-diagonal entries are read
            W0 = 0.5 * ((u0 * dh0 + u1 * dh1 + u2 * dh2) - (h0 * du0 + h1 * du1 + h2 * du2))
            W1 = 0.5 * ((g0 * du0 + g1 * du1 + g2 * du2) - (u0 * dg0 + u1 * dg1 + u2 * dg2))
            W2 = 0.5 * ((h0 * dg0 + h1 * dg1 + h2 * dg2) - (g0 * dh0 + g1 * dh1 + g2 * dh2))
            # Ω̇_d^ = skew part of R_dᵀ R̈_d − W W. The reference subtracts the skew part of
            # W W, which is symmetric for a skew W and so contributes only round-off
            # (O(1e-16 ‖W‖²)); it is left out here (a third of this block's products).
            X0 = 0.5 * ((u0 * eh0 + u1 * eh1 + u2 * eh2) - (h0 * dd0 + h1 * dd1 + h2 * dd2))
            X1 = 0.5 * ((g0 * dd0 + g1 * dd1 + g2 * dd2) - (u0 * eg0 + u1 * eg1 + u2 * eg2))
            X2 = 0.5 * ((h0 * eg0 + h1 * eg1 + h2 * eg2) - (g0 * eh0 + g1 * eh1 + g2 * eh2))
        if not math.isfinite(f + sum(R9) + W0 + W1 + W2 + X0 + X1 + X2):
            _raise_non_finite(state, ref)
        self._prev_t = t
        target = _new(AttitudeTarget)  # frozen_instance, written out (a third cheaper)
        d = target.__dict__
        d['R_d'] = _array(R9).reshape(3, 3)
        d['Omega_d'] = _array((W0, W1, W2))
        d['dOmega_d'] = _array((X0, X1, X2))
        d['phi_c'] = _array((p0, p1, p2))
        d['f'] = f
        d['t'] = t
        d['s_d_branch'] = branch
        return target, (R9s, w0, w1, w2, R9, W0, W1, W2, X0, X1, X2)

    def _finite_difference9(self, R9):
        """Ω_d,k = log(R_d,k−1ᵀ R_d,k)/h (eq. 45), Ω̇_d,k = (Ω_d,k − Ω_d,k−1)/h, warm start."""
        prev = self._prev_R9
        if prev is None:
            out = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        else:
            a00, a01, a02, a10, a11, a12, a20, a21, a22 = prev
            b00, b01, b02, b10, b11, b12, b20, b21, b22 = R9
            h = self.h
            l0, l1, l2 = log_so3_elements(
                a00 * b00 + a10 * b10 + a20 * b20, a00 * b01 + a10 * b11 + a20 * b21,
                a00 * b02 + a10 * b12 + a20 * b22,
                a01 * b00 + a11 * b10 + a21 * b20, a01 * b01 + a11 * b11 + a21 * b21,
                a01 * b02 + a11 * b12 + a21 * b22,
                a02 * b00 + a12 * b10 + a22 * b20, a02 * b01 + a12 * b11 + a22 * b21,
                a02 * b02 + a12 * b12 + a22 * b22)
            W0, W1, W2 = l0 / h, l1 / h, l2 / h
            pw = self._prev_W
            if pw is None:
                out = (W0, W1, W2, 0.0, 0.0, 0.0)
            else:
                out = (W0, W1, W2, (W0 - pw[0]) / h, (W1 - pw[1]) / h, (W2 - pw[2]) / h)
            self._prev_W = (W0, W1, W2)
        self._prev_R9 = R9
        return out


# ========================================================================= batch kernel
def _ones_cross(r):
    """𝟙 × r = (r2 − r1, r0 − r2, r1 − r0), 𝟙 = (1, 1, 1) (Prop. 1, eq. 22)."""
    out = np.empty_like(r)
    np.subtract(r[2], r[1], out=out[0])
    np.subtract(r[0], r[2], out=out[1])
    np.subtract(r[1], r[0], out=out[2])
    return out


def unit_vector_derivs_into(u, du, ddu, ws, tag, r_out):
    """:func:`unit_vector_derivs` for N vehicles in aligned scratch (names prefixed
    ``tag``), r written to r_out."""
    mul = np.multiply
    inv = np.einsum('in,in->n', u, u, out=ws.s(tag + 'inv'))
    np.sqrt(inv, out=inv)
    np.divide(1.0, inv, out=inv)
    r = mul(u, inv, out=r_out)
    dn = np.einsum('in,in->n', r, du, out=ws.s(tag + 'dn'))
    dr = mul(r, dn, out=ws.v(tag + 'dr'))          # dr = (du − r dn)/‖u‖
    np.subtract(du, dr, out=dr)
    dr *= inv
    t = ws.s(tag + 't')
    ddn = np.einsum('in,in->n', dr, du, out=ws.s(tag + 'ddn'))
    ddn += np.einsum('in,in->n', r, ddu, out=t)
    ddr = mul(mul(2.0, dn, out=t), dr, out=ws.v(tag + 'ddr'))  # (ddu − 2 dn dr − r ddn)/‖u‖
    np.subtract(ddu, ddr, out=ddr)
    ddr -= mul(r, ddn, out=ws.v(tag + 'T'))
    ddr *= inv
    return r, dr, ddr


class BatchPositionLaw:
    """Eq. (17)–(21) + Ω_d, Ω̇_d for N vehicles (structure of arrays, core/soa.py); the
    same steps, state and decisions as :class:`PositionController`, per vehicle.

    Parameters as the reference (mass m kg, g m/s², :class:`PositionGains` with diagonal
    P, L_v, step h s) and n, the number of vehicles; ``ws`` the block's
    :class:`~..soa.Scratch` (shared with the block's other kernels; a new one if None).
    Per-vehicle state between calls: :attr:`branch` (N,) int8 (the s_d branch, hysteresis),
    :attr:`switches` (N,) int64 and, for 'finite_difference', the previous R_d and Ω_d.
    ``update(R (3,3,N), b, v, Omega (3,N), ref) -> (phi_c (3,N), f (N,), R_d (3,3,N),
    Omega_d (3,N), dOmega_d (3,N))`` with one reference (a FlatOutput) shared by the fleet.
    The outputs live in ``ws`` until the next call.
    """

    def __init__(self, mass: float, g: float, gains: PositionGains, h: float, n: int,
                 ws: Scratch | None = None):
        _check_methods(gains)
        self.m, self.g, self.h, self.n = float(mass), float(g), float(h), int(n)
        self.pg = gains
        self._Pd = diagonal_of(gains.P, 'P', 'BatchPositionLaw')
        self._Lvd = diagonal_of(gains.L_v, 'L_v', 'BatchPositionLaw')
        self.ws = Scratch(self.n) if ws is None else ws
        self.reset()

    def reset(self) -> None:
        """Forget the s_d branches and the finite-difference history (all vehicles)."""
        self.branch = np.zeros(self.n, dtype=np.int8)
        self.switches = np.zeros(self.n, dtype=np.int64)
        self._prev_R_d = None
        self._prev_Omega_d = None

    def update(self, R, b, v, W, ref):
        """Eq. (17)–(21) + Ω_d, Ω̇_d for every vehicle; as PositionController.update.

        The fields are formed in the aligned scratch with ``out=``, the operations in the
        order of the written-out formulas in the comments."""
        pg, m, g, ws = self.pg, self.m, self.g, self.ws
        ref = with_heading(ref, pg.default_yaw)
        mul, sub = np.multiply, np.subtract
        Pd, Lvd = self._Pd[:, None], self._Lvd[:, None]
        T3 = ws.v('T3')
        bt = sub(b, ref.b[:, None], out=ws.v('bt'))
        vt = sub(v, ref.v[:, None], out=ws.v('vt'))
        phi = mul(Pd, bt, out=ws.v('phi'))               # φ = P b̃ + L_v ṽ + m g e3 − m a_d
        phi += mul(Lvd, vt, out=T3)
        phi[2] += m * g
        phi -= (m * ref.a)[:, None]
        D = pg.drag
        if D:
            phi -= (D * ref.v)[:, None]                  # − D v_d (our addition)
        n_phi = np.einsum('in,in->n', phi, phi, out=ws.s('n_phi'))
        np.sqrt(n_phi, out=n_phi)
        over = n_phi > pg.f_max
        if over.any():
            phi = np.where(over, phi * (pg.f_max / np.where(over, n_phi, 1.0)), phi)
        tiny = n_phi <= 1e-9  # φ̄_c = 0 leaves r3d undefined: keep the hover direction
        if tiny.any():
            phi[:, tiny] = np.array([0.0, 0.0, 1e-9])[:, None]
        r3b = R[:, 2]
        f = np.einsum('in,in->n', r3b, phi, out=ws.s('f_cmd'))
        np.clip(f, pg.f_min, pg.f_max, out=f)
        if pg.omega_d_method != 'analytic':
            r3 = phi / np.sqrt(dot(phi, phi))
            dr3 = ddr3 = np.zeros_like(r3)
            self._RW = (R, W)
            s, ds, dds, c = self._select_branch(r3, dr3, ddr3, ref)
            r2 = c / np.sqrt(dot(c, c))
            r1 = cross(r2, r3)
            R_d = np.stack((r1, r2, r3), axis=1)
            Omega_d, dOmega_d = self._finite_difference(R_d)
            return phi, f, R_d, Omega_d, dOmega_d
        t = ws.s('t')
        a = np.divide(f, m, out=t)                       # a = −(f/m) r3b + g e3
        np.negative(a, out=a)
        a = mul(a, r3b, out=ws.v('a3'))
        a[2] += g
        if D:                                            # − (D/m) v
            a -= mul(D / m, v, out=T3)
            a_model = a.copy()
        am = sub(a, ref.a[:, None], out=a)               # a − a_d
        dphi = mul(Pd, vt, out=ws.v('dphi'))             # φ̇ = P ṽ + L_v (a − a_d) − m j_d
        dphi += mul(Lvd, am, out=T3)
        dphi -= (m * ref.j)[:, None]
        if D:
            dphi -= (D * ref.a)[:, None]                 #     − D a_d
        ROxe3 = mul(R[:, 0], W[1], out=ws.v('ROxe3'))    # R (Ω × e3)
        ROxe3 -= mul(R[:, 1], W[0], out=T3)
        inside = (pg.f_min < f) & (f < pg.f_max)
        df = np.einsum('in,in->n', r3b, dphi, out=ws.s('df'))
        df += np.einsum('in,in->n', phi, ROxe3, out=t)
        df = np.where(inside, df, 0.0)
        da = mul(df, r3b, out=ws.v('da'))                # ȧ = −(ḟ r3b + f R(Ω × e3))/m
        da += mul(f, ROxe3, out=T3)
        np.negative(da, out=da)
        da /= m
        if D:                                            #     − (D/m) a
            da -= mul(D / m, a_model, out=T3)
        ddphi = sub(da, ref.j[:, None], out=da)          # φ̈ = P (a − a_d) + L_v (ȧ − j_d) − m s_d
        ddphi *= Lvd
        ddphi += mul(Pd, am, out=T3)
        ddphi -= (m * ref.s)[:, None]
        if D:
            ddphi -= (D * ref.j)[:, None]                #     − D j_d
        R_d = ws.m('R_d')
        r3, dr3, ddr3 = unit_vector_derivs_into(phi, dphi, ddphi, ws, 'u3', R_d[:, 2])

        self._RW = (R, W)  # the 'body' s_d reads the vehicle's own attitude
        s, ds, dds, c = self._select_branch(r3, dr3, ddr3, ref)
        s = np.broadcast_to(s, r3.shape)
        T3b = ws.v('T3b')
        dc = cross_into(dr3, s, ws.v('dc'), t)          # ċ = ṙ3 × s + r3 × ṡ
        dc += cross_into(r3, ds, T3b, t)
        ddc = cross_into(ddr3, s, ws.v('ddc'), t)       # c̈ = r̈3 × s + 2 ṙ3 × ṡ + r3 × s̈
        T3b = cross_into(dr3, ds, T3b, t)
        T3b *= 2.0
        ddc += T3b
        ddc += cross_into(r3, dds, T3b, t)
        r2, dr2, ddr2 = unit_vector_derivs_into(c, dc, ddc, ws, 'u2', R_d[:, 1])
        r1 = cross_into(r2, r3, R_d[:, 0], t)
        # Ω_d^ = R_dᵀṘ_d: Ω_d = (r3·ṙ2, r1·ṙ3, r2·ṙ1), and with rᵢ·rⱼ = δᵢⱼ
        # (so rᵢ·ṙⱼ = −ṙᵢ·rⱼ) r2·ṙ1 = −r1·ṙ2, which needs no ṙ1. Ω̇_d is the time
        # derivative of those components — equal to the skew part of R_dᵀR̈_d − Ω_d^Ω_d^
        # that PositionController takes; R̈_d's first column is not needed.
        dr1 = cross_into(dr2, r3, ws.v('dr1'), t)        # ṙ1 = ṙ2 × r3 + r2 × ṙ3
        dr1 += cross_into(r2, dr3, T3b, t)
        es = np.einsum
        Omega_d, dOmega_d = ws.v('Omega_d'), ws.v('dOmega_d')
        es('in,in->n', r3, dr2, out=Omega_d[0])
        es('in,in->n', r1, dr3, out=Omega_d[1])
        np.negative(es('in,in->n', r1, dr2, out=Omega_d[2]), out=Omega_d[2])
        # Ω̇_d = (ṙ3·ṙ2 + r3·r̈2, ṙ1·ṙ3 + r1·r̈3, −(ṙ1·ṙ2 + r1·r̈2))
        for i, (x1, y1, x2, y2) in enumerate(((dr3, dr2, r3, ddr2), (dr1, dr3, r1, ddr3),
                                              (dr1, dr2, r1, ddr2))):
            es('in,in->n', x1, y1, out=dOmega_d[i])
            dOmega_d[i] += es('in,in->n', x2, y2, out=t)
        np.negative(dOmega_d[2], out=dOmega_d[2])
        return phi, f, R_d, Omega_d, dOmega_d


    def _candidates(self, r3, ref):
        """s_d of both branches (values only) for every vehicle, (3, N) or (3, 1) each
        (transverse_vector / body_transverse_vector)."""
        pg = self.pg
        if pg.s_d_method == 'prop1':  # 𝟙 × r3d + μ e1, fallback 𝟙 × r3d + μ e2
            s0 = _ones_cross(r3)
            s1 = s0.copy()
            s0[0] += pg.mu
            s1[1] += pg.mu
            return s0, s1
        if pg.s_d_method == 'prop2':
            return A2 @ r3, A2B @ r3
        if pg.s_d_method == 'body':  # the vehicle's own b1 (fallback b2)
            R = self._RW[0]
            return R[:, 0], R[:, 1]
        if pg.s_d_method != 'heading':
            raise ValueError(f'unsupported s_d method {pg.s_d_method!r}')
        c, sn = math.cos(ref.yaw), math.sin(ref.yaw)
        return np.array([[c], [sn], [0.0]]), np.array([[-sn], [c], [0.0]])

    def _derivs(self, use1, dr3, ddr3, ref):
        """ṡ_d, s̈_d of the selected branch (use1: (N,) bool, fallback branch)."""
        pg = self.pg
        if pg.s_d_method == 'prop1':
            return _ones_cross(dr3), _ones_cross(ddr3)
        if pg.s_d_method == 'prop2':
            out = [A2 @ dr3, A2 @ ddr3]
            if use1.any():
                out = [np.where(use1, A2B @ x, y) for x, y in zip((dr3, ddr3), out)]
            return tuple(out)
        if pg.s_d_method == 'body':
            # ṡ = R(Ω × e), s̈ = R(Ω × (Ω × e)) = Ω_e RΩ − |Ω|² R e (Ω̇ taken as 0)
            R, W = self._RW
            ws = self.ws
            t3 = ws.v('sb_T')
            RW = np.einsum('ijn,jn->in', R, W, out=ws.v('sb_RW'))
            ww = np.einsum('in,in->n', W, W, out=ws.s('sb_ww'))
            d0 = np.multiply(R[:, 1], W[2], out=ws.v('sb_d0'))     # R[:, 1] W2 − R[:, 2] W1
            d0 -= np.multiply(R[:, 2], W[1], out=t3)
            dd0 = np.multiply(W[0], RW, out=ws.v('sb_dd0'))        # W0 RW − |W|² R[:, 0]
            dd0 -= np.multiply(ww, R[:, 0], out=t3)
            idx = np.flatnonzero(use1)
            if idx.size == 0:
                return d0, dd0
            if 4 * idx.size > use1.size:
                d1 = R[:, 2] * W[0] - R[:, 0] * W[2]
                dd1 = W[1] * RW - ww * R[:, 1]
                return np.where(use1, d1, d0), np.where(use1, dd1, dd0)
            # few on the fallback (the usual case): overwrite theirs only
            Ri, Wi = R[:, :, idx], W[:, idx]
            d0[:, idx] = Ri[:, 2] * Wi[0] - Ri[:, 0] * Wi[2]
            dd0[:, idx] = Wi[1] * RW[:, idx] - ww[idx] * Ri[:, 1]
            return d0, dd0
        out = []
        for br in (0, 1):
            psi = ref.yaw + 0.5 * math.pi * br
            c, sn = math.cos(psi), math.sin(psi)
            b1 = np.array([[c], [sn], [0.0]])
            b1p = np.array([[-sn], [c], [0.0]])
            out.append((b1p * ref.yaw_rate,
                        b1p * ref.yaw_acc - b1 * (ref.yaw_rate * ref.yaw_rate)))
        if not use1.any():
            return out[0]
        return tuple(np.where(use1, y, x) for x, y in zip(out[0], out[1]))

    def _select_branch(self, r3, dr3, ddr3, ref):
        """Per-vehicle hysteresis switch on ‖r3d × s_d‖ (PositionController._select_branch).

        Returns s_d, ṡ_d, s̈_d (None, None with finite-difference Ω_d) and r3d × s_d.
        ‖r3d × s‖² is taken as |r3d|²|s|² − (r3d·s)² (Lagrange's identity): two dots
        instead of a cross product per candidate.
        """
        pg, ws = self.pg, self.ws
        s0, s1 = self._candidates(r3, ref)
        rr = np.einsum('in,in->n', r3, r3, out=ws.s('sb_rr'))

        def norm(s, tag):
            if s.shape[1] == 1:
                ss = float(np.sum(s * s))
                rs = dot(r3, np.broadcast_to(s, r3.shape))
                return np.sqrt(np.maximum(rr * ss - rs * rs, 0.0))
            # √max(rr·ss − rs², 0) in scratch, the same operations
            ss = np.einsum('in,in->n', s, s, out=ws.s(tag + 'ss'))
            rs = np.einsum('in,in->n', r3, s, out=ws.s(tag + 'rs'))
            np.multiply(rr, ss, out=ss)
            ss -= np.multiply(rs, rs, out=rs)
            return np.sqrt(np.maximum(ss, 0.0, out=ss), out=ss)

        n0, n1 = norm(s0, 'sb_0'), norm(s1, 'sb_1')
        br = self.branch
        to1 = (br == 0) & (n0 < pg.s_d_switch) & (n1 > n0)
        to0 = (br == 1) & ((n0 > pg.s_d_return) | ((n1 < pg.s_d_switch) & (n0 > n1)))
        if to1.any() or to0.any():
            br = np.where(to1, 1, np.where(to0, 0, br)).astype(np.int8)
            self.switches += to1 | to0
            self.branch = br
        use1 = br == 1
        s = np.where(use1, s1, s0) if use1.any() else s0
        c = cross_into(r3, np.broadcast_to(s, r3.shape), ws.v('sb_c'), ws.s('sb_t'))
        if pg.omega_d_method != 'analytic':
            return s, None, None, c
        ds, dds = self._derivs(use1, dr3, ddr3, ref)
        return s, ds, dds, c

    def _finite_difference(self, R_d):
        """Ω_d,k = log(R_d,k−1ᵀR_d,k)/h (eq. 45), Ω̇_d,k = (Ω_d,k − Ω_d,k−1)/h, warm start."""
        zero = np.zeros((3, self.n))
        if self._prev_R_d is None:
            Omega_d, dOmega_d = zero, zero.copy()
        else:
            Omega_d = rotation_log_soa(matTmat(self._prev_R_d, R_d)) / self.h
            dOmega_d = zero if self._prev_Omega_d is None else \
                (Omega_d - self._prev_Omega_d) / self.h
            self._prev_Omega_d = Omega_d
        self._prev_R_d = R_d
        return Omega_d, dOmega_d
