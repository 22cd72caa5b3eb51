"""The finite-time attitude law on TSO(3), paper §4.1, eq. (27)–(38), in its three forms.

Symbols follow the paper. Q = R_dᵀ R is the attitude error, ω = Ω − QᵀΩ_d the angular
velocity error (both body frame FRD), K = diag(k1 > k2 > k3 ≥ 1).

Interpretations (NOTES.md items 6, 7, 13, 15) — each one is a parameter:

* ``p``: Theorem 1 needs p ∈ (1, 2). The simulation's printed ``p = 0.75`` is accepted
  literally (then 1 − 1/p = −1/3 and z_K is no longer a finite-time law) or read as
  1/p = 0.75 (p = 4/3). The configs say which; the default of :class:`AttitudeGains` is
  p = 4/3.
* ``kappa``: a gain. Theorem 1's definition κ^p = σ_min(L_Ω)/σ_max(J) is available as
  :func:`kappa_theorem1`; the paper's simulation uses κ = 0.04.
* Eq. (32)'s ambiguous term ``κ J (ω + QᵀΩ_d)× z_K`` is read as ``κ (J(ω + QᵀΩ_d)) × z_K``:
  it is the only reading for which V̇_rot = −k_p κ (s_Kᵀs_K)^{1/p} − (ψᵀL_Ωψ)^{1/p} holds
  exactly, with V_rot = k_p⟨K, I − Q⟩ + ½ ψᵀJψ (eq. 36 prints it without the ½). The
  test suite checks that identity along the error dynamics (13).
* The fractional powers are regularised: every ``(xᵀx)^{1−1/p}`` is computed as
  ``(xᵀx + ε²)^{1−1/p}``, and H(s_K) of eq. (34) is replaced by the exact derivative of the
  regularised z_K, ``H_ε(s) = I − 2(1 − 1/p) s sᵀ/(sᵀs + ε²)``. With ε = 0 the law is the
  paper's exactly (and the derivative term of eq. 32, singular at s_K = 0 — NOTES item 13 —
  is set to its value 0 at s_K = 0 exactly); with ε > 0 it is smooth everywhere and
  V̇_rot = −k_p κ sᵀs/(sᵀs + ε²)^{1−1/p} − ψᵀLψ/(ψᵀLψ + ε²)^{1−1/p}.

The three forms of eq. (32), side by side, each tested equal to the reference
(test/test_laws_attitude.py):

* **reference** — :func:`finite_time_torque` and the functions of eq. (27)–(36) on numpy
  arrays, any J and L_Ω, and :class:`FiniteTimeAttitudeController` (the stage);
* **fast scalar** — :class:`FastFiniteTimeAttitudeController`: the same terms on Python
  floats (the controller-step target of 25 µs), diagonal J and L_Ω;
* **batch** — :class:`BatchFiniteTimeLaw`: N vehicles as structure of arrays (core/soa.py),
  diagonal J and L_Ω.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..so3 import cross
from ..soa import Scratch, cross_into, diagonal_of
from ..types import AttitudeTarget, RigidBodyState

__all__ = [
    'AttitudeGains', 'kappa_theorem1', 's_K', 'w_K', 'z_K', 'H_matrix', 'psi_vec',
    'attitude_errors', 'finite_time_torque', 'V_rot', 'V_rot_dot_predicted',
    'kinematic_rate_command', 'in_set_S', 'raise_non_finite_torque',
    'FiniteTimeAttitudeController', 'FastFiniteTimeAttitudeController',
    'fast_finite_time_torque', 'attitude_errors_floats', 'attitude_errors_soa',
    'BatchFiniteTimeLaw',
]


# ====================================================================== reference form
@dataclass(frozen=True)
class AttitudeGains:
    """Gains of the finite-time attitude law (Theorem 1, eq. 30–34).

    K : (3,) diagonal of K, k1 > k2 > k3 ≥ 1 (Lemma 2). Not given by the paper for the
        simulation; public re-implementations use (1.2, 1.1, 1.0) (NOTES item 8).
    L_Omega : (3, 3) positive definite gain L_Ω, N·m·s/rad (Theorem 1 needs L_Ω − J ⪰ 0).
    k_p : > 0 (Theorem 1 asks k_p > 1), N·m.
    kappa : > 0, the gain κ of eq. (30), 1/s (NOTES item 7).
    p : exponent of eq. (30); (1, 2) for the theorem, or the paper's literal 0.75.
    eps : ≥ 0, regularisation ε of the fractional powers (module docstring), same units
        as s_K (dimensionless) and ψ (rad/s) — one ε for both.
    """

    K: tuple = (1.2, 1.1, 1.0)
    L_Omega: tuple = ((3.5, 0.0, 0.0), (0.0, 3.5, 0.0), (0.0, 0.0, 3.5))
    k_p: float = 4.5
    kappa: float = 0.04
    p: float = 4.0 / 3.0
    eps: float = 0.0

    @property
    def a(self) -> float:
        """The exponent 1 − 1/p used throughout eq. (30)–(34)."""
        return 1.0 - 1.0 / self.p


def kappa_theorem1(L_Omega, J, p: float) -> float:
    """κ from Theorem 1's definition κ^p = σ_min(L_Ω)/σ_max(J)."""
    sl = np.linalg.svd(np.asarray(L_Omega, dtype=float), compute_uv=False)
    sj = np.linalg.svd(np.asarray(J, dtype=float), compute_uv=False)
    return float((sl.min() / sj.max()) ** (1.0 / p))


def in_set_S(Q) -> bool:
    """Membership of the set S of eq. (28): Q_ii ≥ 0 and Q_ij Q_ji ≤ 0 for i ≠ j.

    NOTES item 3c: S does not contain I in its interior.
    """
    Q = np.asarray(Q)
    if np.any(np.diag(Q) < 0.0):
        return False
    for i, j in ((0, 1), (0, 2), (1, 2)):
        if Q[i, j] * Q[j, i] > 0.0:
            return False
    return True


def s_K(Q, K) -> np.ndarray:
    """s_K(Q) = Σ_i k_i (Qᵀ e_i) × e_i, eq. (27). (3,), dimensionless.

    (Qᵀe_i is the i-th row of Q; written out component-wise.)
    """
    k1, k2, k3 = K[0], K[1], K[2]
    # (Qᵀe_i) × e_i for row r = Q[i]:  r × e1 = (0, r2, −r1), r × e2 = (−r2, 0, r0),
    # r × e3 = (r1, −r0, 0).
    return np.array([
        k2 * (-Q[1][2]) + k3 * Q[2][1],
        k1 * Q[0][2] + k3 * (-Q[2][0]),
        k1 * (-Q[0][1]) + k2 * Q[1][0],
    ])


def w_K(Q, omega, K) -> np.ndarray:
    """w(Q, ω) = d/dt s_K(Q) = Σ_i k_i e_i × (ω × Qᵀe_i), eq. (31). (3,), 1/s."""
    out = np.zeros(3)
    for i in range(3):
        e = np.zeros(3)
        e[i] = 1.0
        out += K[i] * cross(e, cross(omega, Q[i]))
    return out


def _reg_pow(xx: float, a: float, eps: float) -> float:
    """(xᵀx + ε²)^a, the denominator of eq. (30)/(32).

    Returns 0 (meaning "the quotient is 0") when xᵀx = ε = 0: there the numerator
    vanishes too and 0 is the quotient's continuous extension (z_K, the damping term).
    """
    base = xx + eps * eps
    if base == 0.0:
        return 0.0
    return base ** a


def z_K(s, a: float, eps: float = 0.0) -> np.ndarray:
    """z_K = s_K / (s_Kᵀs_K + ε²)^{1−1/p}, eq. (30) (regularised; ε = 0 is the paper's).

    Continuous at s_K = 0 with value 0 for 1 − 1/p < 1.
    """
    d = _reg_pow(float(s @ s), a, eps)
    if d == 0.0:
        return np.zeros(3)
    return s / d


def H_matrix(s, a: float, eps: float = 0.0) -> np.ndarray:
    """H(s) = I − 2(1 − 1/p) s sᵀ/(sᵀs + ε²), eq. (34) (regularised)."""
    base = float(s @ s) + eps * eps
    if base == 0.0:
        return np.eye(3)
    return np.eye(3) - (2.0 * a / base) * np.outer(s, s)


def psi_vec(omega, z, kappa: float) -> np.ndarray:
    """ψ(Q, ω) = ω + κ z_K(Q), eq. (33)."""
    return omega + kappa * z


def attitude_errors(R, Omega, R_d, Omega_d):
    """Q = R_dᵀR and ω = Ω − QᵀΩ_d (§3 definitions)."""
    Q = R_d.T @ R
    omega = Omega - Q.T @ Omega_d
    return Q, omega


def finite_time_torque(Q, omega, Omega_d, dOmega_d, J, gains: AttitudeGains) -> np.ndarray:
    """Finite-time attitude tracking torque τ, eq. (32). (3,), N·m, body FRD.

    τ = J(QᵀΩ̇_d − κ H(s_K) w / (s_Kᵀs_K)^{1−1/p})
        + (QᵀΩ_d)× J(QᵀΩ_d − κ z_K) + κ J(z_K × QᵀΩ_d)
        + κ (J(ω + QᵀΩ_d)) × z_K − k_p s_K − L_Ω ψ / (ψᵀL_Ωψ)^{1−1/p}

    Parameters: Q (3,3) attitude error; omega (3,) rad/s; Omega_d, dOmega_d (3,) desired
    body rate and its derivative (FRD); J (3,3) the controller's inertia model, kg·m².
    """
    K, kappa, a, eps = gains.K, gains.kappa, gains.a, gains.eps
    L = np.asarray(gains.L_Omega, dtype=float)
    s = s_K(Q, K)
    w = w_K(Q, omega, K)
    z = z_K(s, a, eps)
    psi = psi_vec(omega, z, kappa)
    QtWd = Q.T @ Omega_d

    d_s = _reg_pow(float(s @ s), a, eps)
    # Derivative term of eq. (32); singular at s = 0 when ε = 0 (NOTES item 13): there
    # it is set to 0, the value z_K itself takes.
    deriv = (H_matrix(s, a, eps) @ w) / d_s if d_s != 0.0 else np.zeros(3)
    Lpsi = L @ psi
    d_psi = _reg_pow(float(psi @ Lpsi), a, eps)
    damp = Lpsi / d_psi if d_psi != 0.0 else np.zeros(3)

    return (J @ (Q.T @ dOmega_d - kappa * deriv)
            + cross(QtWd, J @ (QtWd - kappa * z))
            + kappa * (J @ cross(z, QtWd))
            + kappa * cross(J @ (omega + QtWd), z)
            - gains.k_p * s
            - damp)


def V_rot(Q, omega, J, gains: AttitudeGains) -> float:
    """Lyapunov function V_rot = k_p ⟨K, I − Q⟩ + ½ ψᵀJψ, eq. (36) with the ½ (NOTES 15)."""
    K = np.asarray(gains.K, dtype=float)
    s = s_K(Q, gains.K)
    psi = psi_vec(omega, z_K(s, gains.a, gains.eps), gains.kappa)
    return float(gains.k_p * np.sum(K * (1.0 - np.diag(Q))) + 0.5 * psi @ J @ psi)


def V_rot_dot_predicted(Q, omega, gains: AttitudeGains) -> float:
    """The closed-loop V̇_rot that eq. (32) is built to give (proof of Theorem 1):
    −k_p κ sᵀs/(sᵀs + ε²)^{1−1/p} − ψᵀLψ/(ψᵀLψ + ε²)^{1−1/p}."""
    a, eps = gains.a, gains.eps
    L = np.asarray(gains.L_Omega, dtype=float)
    s = s_K(Q, gains.K)
    psi = psi_vec(omega, z_K(s, a, eps), gains.kappa)
    ss = float(s @ s)
    pp = float(psi @ L @ psi)
    t1 = ss / _reg_pow(ss, a, eps) if ss > 0.0 else 0.0
    t2 = pp / _reg_pow(pp, a, eps) if pp > 0.0 else 0.0
    return -gains.k_p * gains.kappa * t1 - t2


def kinematic_rate_command(Q, Omega_d, gains: AttitudeGains) -> np.ndarray:
    """Body-rate command of the kinematic stage, Ω_cmd = QᵀΩ_d − κ z_K(Q) (FRD, rad/s).

    This is ω = −κ z_K(Q) of the proof of Theorem 1 (eq. 35) expressed as a body rate;
    an autopilot's rate loop (PX4 over MAVLink) can track it.
    """
    s = s_K(Q, gains.K)
    return Q.T @ Omega_d - gains.kappa * z_K(s, gains.a, gains.eps)


def raise_non_finite_torque(tau, state: RigidBodyState, target: AttitudeTarget,
                            what: str) -> None:
    """Raise a ValueError naming the non-finite input that made ``tau`` non-finite, so
    that a bad state or target is reported by field instead of reaching the rotors."""
    state.check_finite('state')
    for name in ('R_d', 'Omega_d', 'dOmega_d'):
        val = np.asarray(getattr(target, name), dtype=float)
        if not np.all(np.isfinite(val)):
            raise ValueError(f'target.{name} must be finite, got {val.tolist()}')
    raise ValueError(f'{what} is not finite ({tau.tolist()}) for finite inputs (overflow?)')


class FiniteTimeAttitudeController:
    """Stateless wrapper with the stage contract ``update(state, target) -> tau``.

    Parameters: J (3,3) inertia model used by the law (kg·m², FRD), gains AttitudeGains.
    ``update`` takes a :class:`RigidBodyState` (R, Omega used) and an
    :class:`AttitudeTarget` (R_d, Omega_d, dOmega_d used) and returns τ (3,), N·m, FRD.
    """

    def __init__(self, J, gains: AttitudeGains):
        self.J = np.asarray(J, dtype=float)
        self.gains = gains

    def update(self, state: RigidBodyState, target: AttitudeTarget) -> np.ndarray:
        Q, omega = attitude_errors(state.R, state.Omega, target.R_d, target.Omega_d)
        tau = finite_time_torque(Q, omega, target.Omega_d, target.dOmega_d, self.J, self.gains)
        if not math.isfinite(float(tau.sum())):
            raise_non_finite_torque(tau, state, target, 'attitude torque')
        return tau


# ===================================================================== fast scalar form
_array = np.array


def _torque(q, o0, o1, o2, c0, c1, c2, X0, X1, X2, consts):
    """τ of eq. (32) on floats: q is Q row-major (9), ω, c = QᵀΩ_d, Ω̇_d (3 each);
    consts = (diagonals of J and L_Ω (3 each), K (3), κ, 1 − 1/p, ε, k_p).

    Term by term as :func:`finite_time_torque`; returns a 3-tuple. The products with the
    diagonal J and L_Ω are three multiplications: the reference's off-diagonal zeros add
    exactly 0.
    """
    (j00, j11, j22), (L0, L1, L2), (k1, k2, k3), kappa, a, eps, k_p = consts
    q00, q01, q02, q10, q11, q12, q20, q21, q22 = q
    # eq. (27): s_K = Σ k_i (Qᵀe_i) × e_i
    s0 = k2 * (-q12) + k3 * q21
    s1 = k1 * q02 + k3 * (-q20)
    s2 = k1 * (-q01) + k2 * q10
    # eq. (31): w = Σ k_i e_i × (ω × Qᵀe_i); only the components e_i × (·) keeps
    w0 = k2 * (o0 * q11 - o1 * q10) - k3 * (o2 * q20 - o0 * q22)
    w1 = -k1 * (o0 * q01 - o1 * q00) + k3 * (o1 * q22 - o2 * q21)
    w2 = k1 * (o2 * q00 - o0 * q02) - k2 * (o1 * q12 - o2 * q11)
    # eq. (30): z_K = s/(sᵀs + ε²)^{1−1/p}; 0 where the denominator is 0
    # (_reg_pow, written out here and below)
    eps2 = eps * eps
    ss = s0 * s0 + s1 * s1 + s2 * s2
    base = ss + eps2
    d_s = base ** a if base != 0.0 else 0.0
    if d_s != 0.0:
        z0, z1, z2 = s0 / d_s, s1 / d_s, s2 / d_s
    else:
        z0 = z1 = z2 = 0.0
    # eq. (33): ψ = ω + κ z_K
    y0, y1, y2 = o0 + kappa * z0, o1 + kappa * z1, o2 + kappa * z2
    # Qᵀ Ω̇_d
    e0 = q00 * X0 + q10 * X1 + q20 * X2
    e1 = q01 * X0 + q11 * X1 + q21 * X2
    e2 = q02 * X0 + q12 * X1 + q22 * X2
    # eq. (34) derivative term H_ε(s) w/(sᵀs + ε²)^{1−1/p}, H = I − 2(1−1/p) s sᵀ/(sᵀs+ε²);
    # set to 0 where singular (ε = 0, s = 0: NOTES item 13)
    if d_s != 0.0:
        k = (2.0 * a / base) * (s0 * w0 + s1 * w1 + s2 * w2)
        h0, h1, h2 = (w0 - k * s0) / d_s, (w1 - k * s1) / d_s, (w2 - k * s2) / d_s
    else:
        h0 = h1 = h2 = 0.0
    # damping L_Ω ψ/(ψᵀL_Ωψ + ε²)^{1−1/p}
    l0, l1, l2 = L0 * y0, L1 * y1, L2 * y2
    base_psi = (y0 * l0 + y1 * l1 + y2 * l2) + eps2
    d_psi = base_psi ** a if base_psi != 0.0 else 0.0
    if d_psi != 0.0:
        l0, l1, l2 = l0 / d_psi, l1 / d_psi, l2 / d_psi
    else:
        l0 = l1 = l2 = 0.0
    # J(QᵀΩ̇_d − κ H w/(·))
    m0, m1, m2 = e0 - kappa * h0, e1 - kappa * h1, e2 - kappa * h2
    t0, t1, t2 = j00 * m0, j11 * m1, j22 * m2
    # (QᵀΩ_d)× J(QᵀΩ_d − κ z_K)
    m0, m1, m2 = c0 - kappa * z0, c1 - kappa * z1, c2 - kappa * z2
    n0, n1, n2 = j00 * m0, j11 * m1, j22 * m2
    t0 += c1 * n2 - c2 * n1
    t1 += c2 * n0 - c0 * n2
    t2 += c0 * n1 - c1 * n0
    # κ J(z_K × QᵀΩ_d)
    m0, m1, m2 = z1 * c2 - z2 * c1, z2 * c0 - z0 * c2, z0 * c1 - z1 * c0
    t0 += kappa * (j00 * m0)
    t1 += kappa * (j11 * m1)
    t2 += kappa * (j22 * m2)
    # κ (J(ω + QᵀΩ_d)) × z_K
    m0, m1, m2 = o0 + c0, o1 + c1, o2 + c2
    n0, n1, n2 = j00 * m0, j11 * m1, j22 * m2
    t0 += kappa * (n1 * z2 - n2 * z1)
    t1 += kappa * (n2 * z0 - n0 * z2)
    t2 += kappa * (n0 * z1 - n1 * z0)
    # − k_p s_K − damping
    return t0 - k_p * s0 - l0, t1 - k_p * s1 - l1, t2 - k_p * s2 - l2


def attitude_errors_floats(b, w0, w1, w2, a, W0, W1, W2):
    """:func:`attitude_errors` on floats: R = b, R_d = a (9 floats each, row-major), Ω, Ω_d
    (3 each) → (Q = R_dᵀR (9 floats, row-major), ω = Ω − QᵀΩ_d and c = QᵀΩ_d (3 each)).

    Scalar products, not numpy's: inside the control step each small numpy product costs
    ~1.5 µs. Q and ω then differ from the reference's in the last bits, which matters only
    where the law itself is ill-conditioned — at s_K, ψ within round-off of 0 with p near
    2, where z_K ~ s/|s|^{2(1−1/p)} takes the direction of the rounding error (the error
    bound of test/test_laws_attitude.py grows there accordingly).
    """
    b00, b01, b02, b10, b11, b12, b20, b21, b22 = b
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = a
    q00 = a00 * b00 + a10 * b10 + a20 * b20
    q01 = a00 * b01 + a10 * b11 + a20 * b21
    q02 = a00 * b02 + a10 * b12 + a20 * b22
    q10 = a01 * b00 + a11 * b10 + a21 * b20
    q11 = a01 * b01 + a11 * b11 + a21 * b21
    q12 = a01 * b02 + a11 * b12 + a21 * b22
    q20 = a02 * b00 + a12 * b10 + a22 * b20
    q21 = a02 * b01 + a12 * b11 + a22 * b21
    q22 = a02 * b02 + a12 * b12 + a22 * b22
    c0 = q00 * W0 + q10 * W1 + q20 * W2
    c1 = q01 * W0 + q11 * W1 + q21 * W2
    c2 = q02 * W0 + q12 * W1 + q22 * W2
    return (q00, q01, q02, q10, q11, q12, q20, q21, q22), w0 - c0, w1 - c1, w2 - c2, c0, c1, c2


def _torque_consts(J, gains: AttitudeGains, form: str) -> tuple:
    return (tuple(diagonal_of(J, 'J', form).tolist()),
            tuple(diagonal_of(gains.L_Omega, 'L_Omega', form).tolist()),
            tuple(float(k) for k in gains.K), float(gains.kappa), float(gains.a),
            float(gains.eps), float(gains.k_p))


def fast_finite_time_torque(Q, omega, Omega_d, dOmega_d, J, gains: AttitudeGains) -> np.ndarray:
    """Finite-time attitude torque τ, eq. (32), on floats; the contract of
    :func:`finite_time_torque` (arrays in, (3,) N·m FRD out), diagonal J and L_Ω."""
    Q = np.asarray(Q, dtype=float)
    o0, o1, o2 = (float(x) for x in omega)
    c0, c1, c2 = (Q.T @ np.asarray(Omega_d, dtype=float)).tolist()  # as the reference
    X0, X1, X2 = (float(x) for x in dOmega_d)
    return _array(_torque(tuple(Q.reshape(9).tolist()), o0, o1, o2, c0, c1, c2, X0, X1, X2,
                          _torque_consts(J, gains, 'fast_finite_time_torque')))


class FastFiniteTimeAttitudeController(FiniteTimeAttitudeController):
    """:class:`FiniteTimeAttitudeController` (eq. 32) on floats; ``update(state, target)
    -> tau`` (3,), N·m, FRD. Parameters as the reference: J (3,3) kg·m², AttitudeGains
    (read once, at construction); J and L_Ω diagonal (ValueError otherwise)."""

    def __init__(self, J, gains: AttitudeGains):
        super().__init__(J, gains)
        self._consts = _torque_consts(self.J, gains, 'FastFiniteTimeAttitudeController')

    def update(self, state: RigidBodyState, target: AttitudeTarget) -> np.ndarray:
        W0, W1, W2 = target.Omega_d.tolist()
        w0, w1, w2 = state.Omega.tolist()
        X0, X1, X2 = target.dOmega_d.tolist()
        t0, t1, t2 = self.torque_floats(state.R.ravel().tolist(), w0, w1, w2,
                                        target.R_d.ravel().tolist(), W0, W1, W2, X0, X1, X2)
        if not math.isfinite(t0 + t1 + t2):
            # the reference's checks and messages (one implementation of the naming)
            return super().update(state, target)
        return _array((t0, t1, t2))

    def torque_floats(self, R9, w0, w1, w2, Rd9, W0, W1, W2, X0, X1, X2) -> tuple:
        """τ (3 floats) for R, R_d (9 floats each, row-major), Ω, Ω_d, Ω̇_d (3 each);
        NaN where the float arithmetic overflows or divides by zero (numpy's NaN/inf)."""
        try:
            q, o0, o1, o2, c0, c1, c2 = attitude_errors_floats(R9, w0, w1, w2, Rd9, W0, W1, W2)
            return _torque(q, o0, o1, o2, c0, c1, c2, X0, X1, X2, self._consts)
        except (ZeroDivisionError, OverflowError):
            return math.nan, math.nan, math.nan


# ========================================================================= batch kernel
def attitude_errors_soa(R, R_d, Omega_d, dOmega_d, ws: Scratch):
    """:func:`attitude_errors` for N vehicles (core/soa.py layout): Q = R_dᵀR (3,3,N),
    QᵀΩ_d and QᵀΩ̇_d (3,N), in ``ws`` ('Q', 'QtWd', 'QtdWd'); ω = Ω − QᵀΩ_d is formed by
    the laws that need it."""
    Q = np.einsum('kin,kjn->ijn', R_d, R, out=ws.m('Q'))             # R_dᵀ R
    QtWd = np.einsum('kjn,kn->jn', Q, Omega_d, out=ws.v('QtWd'))     # Qᵀ Ω_d
    QtdWd = np.einsum('kjn,kn->jn', Q, dOmega_d, out=ws.v('QtdWd'))  # Qᵀ Ω̇_d
    return Q, QtWd, QtdWd


class BatchFiniteTimeLaw:
    """Eq. (32) for N vehicles (structure of arrays, core/soa.py), as
    :func:`finite_time_torque` per vehicle.

    Parameters: J (3,3) diagonal inertia model (kg·m², FRD), :class:`AttitudeGains` with a
    diagonal L_Ω, ``ws`` the block's :class:`~..soa.Scratch` (names 'ft_*', 'omega').
    ``torque(Q (3,3,N), Omega (3,N), QtWd, QtdWd (3,N)) -> tau (3,N)`` N·m FRD, with the
    inputs of :func:`attitude_errors_soa`; τ lives in ``ws`` until the next call.
    The operations are those of the written-out formula in the comments, in that order.
    """

    def __init__(self, J, gains: AttitudeGains, ws: Scratch):
        self.ag, self.ws = gains, ws
        self._Jd = diagonal_of(J, 'J', 'BatchFiniteTimeLaw')
        self._Ld = diagonal_of(gains.L_Omega, 'L_Omega', 'BatchFiniteTimeLaw')

    def torque(self, Q, W, QtWd, QtdWd):
        """τ of eq. (32) for every vehicle, ω = Ω − QᵀΩ_d."""
        ag, ws = self.ag, self.ws
        omega = np.subtract(W, QtWd, out=ws.v('omega'))
        mul, add, sub = np.multiply, np.add, np.subtract
        k1, k2, k3 = ag.K
        kappa, a, eps = ag.kappa, ag.a, ag.eps
        Jd, Ld = self._Jd[:, None], self._Ld[:, None]
        t = ws.s('ft_t')
        s = ws.v('ft_s')      # s = (−k2 Q12 + k3 Q21, k1 Q02 − k3 Q20, −k1 Q01 + k2 Q10)
        mul(-k2, Q[1, 2], out=s[0])
        s[0] += mul(k3, Q[2, 1], out=t)
        mul(k1, Q[0, 2], out=s[1])
        s[1] -= mul(k3, Q[2, 0], out=t)
        mul(-k1, Q[0, 1], out=s[2])
        s[2] += mul(k2, Q[1, 0], out=t)
        o0, o1, o2 = omega
        # x_i = ω × (row i of Q); w = Σ k_i e_i × x_i needs six components of the x_i
        x = {}
        for key, (oa, qa, ob, qb) in (('01', (o2, Q[0, 0], o0, Q[0, 2])),
                                      ('02', (o0, Q[0, 1], o1, Q[0, 0])),
                                      ('10', (o1, Q[1, 2], o2, Q[1, 1])),
                                      ('12', (o0, Q[1, 1], o1, Q[1, 0])),
                                      ('20', (o1, Q[2, 2], o2, Q[2, 1])),
                                      ('21', (o2, Q[2, 0], o0, Q[2, 2]))):
            xi = mul(oa, qa, out=ws.s('ft_x' + key))
            xi -= mul(ob, qb, out=t)
            x[key] = xi
        w = ws.v('ft_w')      # w = (k2 x12 − k3 x21, −k1 x02 + k3 x20, k1 x01 − k2 x10)
        mul(k2, x['12'], out=w[0])
        w[0] -= mul(k3, x['21'], out=t)
        mul(-k1, x['02'], out=w[1])
        w[1] += mul(k3, x['20'], out=t)
        mul(k1, x['01'], out=w[2])
        w[2] -= mul(k2, x['10'], out=t)
        base = np.einsum('in,in->n', s, s, out=ws.s('ft_base'))
        base += eps * eps
        pos = base > 0.0
        inv_d = ws.s('ft_inv_d')
        if pos.all():
            safe = base
            np.power(safe, -a, out=inv_d)  # 1/(sᵀs + ε²)^a
        else:
            safe = np.where(pos, base, 1.0)
            inv_d[:] = np.where(pos, safe ** (-a), 0.0)  # 0 where s = ε = 0
        z = mul(s, inv_d, out=ws.v('ft_z'))
        T, T2 = ws.v('ft_T'), ws.v('ft_T2')
        sw = np.einsum('in,in->n', s, w, out=t)  # Hw = w − (2a (s·w)/safe) s
        mul(2.0 * a, sw, out=sw)
        sw /= safe
        deriv = sub(w, mul(sw, s, out=T), out=w)
        deriv *= inv_d
        psi = mul(kappa, z, out=ws.v('ft_psi'))
        add(omega, psi, out=psi)
        Lpsi = mul(Ld, psi, out=ws.v('ft_Lpsi'))
        bp = np.einsum('in,in->n', psi, Lpsi, out=ws.s('ft_bp'))
        bp += eps * eps
        pp = bp > 0.0
        if pp.all():
            damp = mul(Lpsi, np.power(bp, -a, out=bp), out=Lpsi)
        else:
            damp = Lpsi * np.where(pp, np.where(pp, bp, 1.0) ** (-a), 0.0)
        # τ = J(QᵀΩ̇_d − κ ż) + QᵀΩ_d × J(QᵀΩ_d − κ z) + κ J(z × QᵀΩ_d)
        #     + κ (J(ω + QᵀΩ_d)) × z − k_p s − damp
        tau = mul(kappa, deriv, out=ws.v('ft_tau'))
        sub(QtdWd, tau, out=tau)
        tau *= Jd
        mul(kappa, z, out=T)
        sub(QtWd, T, out=T)
        T *= Jd
        tau += cross_into(QtWd, T, T2, t)
        cross_into(z, QtWd, T2, t)
        T2 *= Jd
        T2 *= kappa
        tau += T2
        add(omega, QtWd, out=T)
        T *= Jd
        T2 = cross_into(T, z, T2, t)
        T2 *= kappa
        tau += T2
        tau -= mul(ag.k_p, s, out=T)
        tau -= damp
        return tau
