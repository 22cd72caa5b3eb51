"""Finite-time attitude tracking on TSO(3), paper §4.1, eq. (27)–(38).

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
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .so3 import cross
from .types import AttitudeTarget, RigidBodyState

__all__ = [
    'AttitudeGains', 'kappa_theorem1', 's_K', 'w_K', 'z_K', 'H_matrix', 'psi_vec',
    'attitude_errors', 'finite_time_torque', 'V_rot', 'V_rot_dot_predicted',
    'kinematic_rate_command', 'in_set_S', 'FiniteTimeAttitudeController',
]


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
