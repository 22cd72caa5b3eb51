"""The geometric SE(3) attitude law of Lee, Leok & McClamroch (CDC 2010), a baseline.

A selectable alternative to the finite-time law of eq. (32) with the same stage contract
``update(state, target) -> tau`` (``closed_loop.build_stages(sc, attitude=...)`` takes
it); the position stage (eq. 17–21), mixer and plant are unchanged. Body frame FRD,
attitude R body → NED, as everywhere in core:

    e_R = ½ (R_dᵀR − RᵀR_d)^∨                      (rad, |e_R| = sin Φ)
    e_Ω = Ω − RᵀR_d Ω_d                            (rad/s)
    τ   = −k_R e_R − k_Ω e_Ω + Ω × JΩ − J(Ω^ RᵀR_d Ω_d − RᵀR_d Ω̇_d)     (N·m)

With Q = R_dᵀR this is e_R = ½ (Q − Qᵀ)^∨ and e_Ω = Ω − QᵀΩ_d — the ω of eq. (32).
The nominal gains (k_R, k_Ω) = (8.81, 2.54) are Lee et al.'s for this vehicle (their §V,
J = diag(0.0820, 0.0845, 0.1377)); gains matched to the finite-time law's peak torque are
an experiment (tools/experiments/matched_gains.py).

Two forms, side by side, tested equal (test/test_laws_lee.py): the **reference**
:func:`lee_torque` / :class:`LeeAttitudeController` and the **batch** kernel
:class:`BatchLeeLaw` (N vehicles, structure of arrays, per-vehicle gains). No fast scalar
form: no measured target needs one (the shipped configurations fly the finite-time law).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..so3 import cross
from ..soa import Scratch, diagonal_of
from ..soa import cross as cross_soa
from ..types import AttitudeTarget, RigidBodyState
from .attitude import raise_non_finite_torque

__all__ = ['LeeGains', 'LEE_NOMINAL', 'lee_errors', 'lee_torque', 'LeeAttitudeController',
           'BatchLeeLaw']


# ====================================================================== reference form
@dataclass(frozen=True)
class LeeGains:
    """k_R (N·m/rad) and k_Omega (N·m·s/rad): scalars or (3,) diagonals, all > 0."""

    k_R: float | tuple = 8.81
    k_Omega: float | tuple = 2.54

    def __post_init__(self):
        for name in ('k_R', 'k_Omega'):
            val = np.asarray(getattr(self, name), dtype=float)
            if val.shape not in ((), (3,)) or not np.all(np.isfinite(val)) or np.any(val <= 0):
                raise ValueError(f'{name}: must be a positive finite scalar or 3-vector, '
                                 f'got {val.tolist()}')

    def diag(self) -> tuple[np.ndarray, np.ndarray]:
        """(k_R, k_Omega) as (3,) arrays."""
        return (np.broadcast_to(np.asarray(self.k_R, float), (3,)).copy(),
                np.broadcast_to(np.asarray(self.k_Omega, float), (3,)).copy())

    def scaled(self, s: float) -> 'LeeGains':
        """k_R → s k_R, k_Ω → √s k_Ω (constant damping ratio)."""
        kR, kW = self.diag()
        return LeeGains(tuple((s * kR).tolist()), tuple((math.sqrt(s) * kW).tolist()))


LEE_NOMINAL = LeeGains()


def lee_errors(R, Omega, R_d, Omega_d):
    """e_R = ½(R_dᵀR − RᵀR_d)^∨ and e_Ω = Ω − RᵀR_dΩ_d, both (3,), body FRD."""
    Q = R_d.T @ R
    e_R = 0.5 * np.array([Q[2, 1] - Q[1, 2], Q[0, 2] - Q[2, 0], Q[1, 0] - Q[0, 1]])
    QtWd = Q.T @ Omega_d
    return e_R, Omega - QtWd, Q, QtWd


def lee_torque(R, Omega, R_d, Omega_d, dOmega_d, J, gains: LeeGains) -> np.ndarray:
    """τ = −k_R e_R − k_Ω e_Ω + Ω×JΩ − J(Ω^ RᵀR_dΩ_d − RᵀR_dΩ̇_d). (3,), N·m, FRD."""
    kR, kW = gains.diag()
    e_R, e_W, Q, QtWd = lee_errors(R, Omega, R_d, Omega_d)
    return (-kR * e_R - kW * e_W + cross(Omega, J @ Omega)
            - J @ (cross(Omega, QtWd) - Q.T @ dOmega_d))


class LeeAttitudeController:
    """Stage ``update(state, target) -> tau`` (N·m, FRD) with the Lee–Leok–McClamroch law.

    Parameters: J (3,3) inertia model (kg·m², FRD), gains :class:`LeeGains`. Uses
    state.R, state.Omega and target.R_d, Omega_d, dOmega_d, like
    :class:`~.attitude.FiniteTimeAttitudeController`.
    """

    def __init__(self, J, gains: LeeGains = LEE_NOMINAL):
        self.J = np.asarray(J, dtype=float)
        self.gains = gains

    def update(self, state: RigidBodyState, target: AttitudeTarget) -> np.ndarray:
        tau = lee_torque(state.R, state.Omega, target.R_d, target.Omega_d, target.dOmega_d,
                         self.J, self.gains)
        if not math.isfinite(float(tau.sum())):
            raise_non_finite_torque(tau, state, target, 'Lee torque')
        return tau


# ========================================================================= batch kernel
class BatchLeeLaw:
    """:func:`lee_torque` for N vehicles (structure of arrays, core/soa.py).

    Parameters: J (3,3) diagonal inertia model (kg·m², FRD); gains a :class:`LeeGains`
    (shared) or a pair (k_R, k_Ω) of arrays broadcastable to (3, N) (per-vehicle gains: one
    batch run scans gains, tools/experiments/matched_gains.py); ``ws`` unused (the same
    constructor as :class:`~.attitude.BatchFiniteTimeLaw`).
    ``torque(Q (3,3,N), Omega (3,N), QtWd, QtdWd (3,N)) -> tau (3,N)``, N·m FRD, with the
    inputs of :func:`~.attitude.attitude_errors_soa`.
    """

    def __init__(self, J, gains, n: int, ws: Scratch | None = None):
        self._Jd = diagonal_of(J, 'J', 'BatchLeeLaw')
        self.kR, self.kW = self.gain_arrays(gains, n)

    @staticmethod
    def gain_arrays(gains, n: int) -> tuple:
        """(k_R, k_Ω) as arrays: (3, 1) for a :class:`LeeGains`, (3, n) for per-vehicle
        gains (a pair of arrays broadcastable to (3, n))."""
        if isinstance(gains, LeeGains):
            kR, kW = gains.diag()
            return kR[:, None], kW[:, None]
        return (np.broadcast_to(np.asarray(gains[0], float).reshape(3, -1), (3, n)),
                np.broadcast_to(np.asarray(gains[1], float).reshape(3, -1), (3, n)))

    def torque(self, Q, W, QtWd, QtdWd):
        """τ = −k_R e_R − k_Ω e_Ω + Ω×JΩ − J(Ω × QᵀΩ_d − QᵀΩ̇_d) for every vehicle."""
        Jd = self._Jd[:, None]
        e_R = 0.5 * np.stack((Q[2, 1] - Q[1, 2], Q[0, 2] - Q[2, 0], Q[1, 0] - Q[0, 1]))
        e_W = W - QtWd
        return (-self.kR * e_R - self.kW * e_W + cross_soa(W, Jd * W)
                - Jd * (cross_soa(W, QtWd) - QtdWd))
