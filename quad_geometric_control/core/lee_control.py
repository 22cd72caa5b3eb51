"""Geometric SE(3) attitude tracking of Lee, Leok & McClamroch (CDC 2010), a baseline.

A selectable alternative to the finite-time law of eq. (32) with the same stage contract
``update(state, target) -> tau`` (``closed_loop.build_stages(sc, attitude=...)`` takes
it); the position stage (eq. 17–21), mixer and plant are unchanged. Body frame FRD,
attitude R body → NED, as everywhere in core:

    e_R = ½ (R_dᵀR − RᵀR_d)^∨                      (rad, |e_R| = sin Φ)
    e_Ω = Ω − RᵀR_d Ω_d                            (rad/s)
    τ   = −k_R e_R − k_Ω e_Ω + Ω × JΩ − J(Ω^ RᵀR_d Ω_d − RᵀR_d Ω̇_d)     (N·m)

With Q = R_dᵀR this is e_R = ½ (Q − Qᵀ)^∨ and e_Ω = Ω − QᵀΩ_d — the ω of eq. (32).

Gains matched to the finite-time law (:func:`match_peak_torque`). "Same peak torque" is
defined on a reference manoeuvre — a closed-loop run of a scenario (its trajectory, its
initial state, optionally another initial attitude): the peak of the commanded ‖τ‖ over
the run. The Lee gains are scaled along one curve, k_R = s k_R0, k_Ω = √s k_Ω0 (which keeps
the damping ratio k_Ω/(2√(k_R J)) of the nominal gains), and s is found so that the Lee
law's peak commanded torque equals the finite-time law's on the same manoeuvre: a
log-spaced grid of s in one batch run, then a second, finer grid in the bracketing cell,
then linear interpolation. The nominal (k_R0, k_Ω0) = (8.81, 2.54) are Lee et al.'s for
this vehicle (their §V, J = diag(0.0820, 0.0845, 0.1377)).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .attitude_control import raise_non_finite_torque
from .so3 import cross
from .types import AttitudeTarget, RigidBodyState

__all__ = ['LeeGains', 'LEE_NOMINAL', 'lee_errors', 'lee_torque', 'LeeAttitudeController',
           'match_peak_torque']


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
    :class:`~.attitude_control.FiniteTimeAttitudeController`.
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


def match_peak_torque(sc, R0=None, steps: int | None = None, nominal: LeeGains = LEE_NOMINAL,
                      s_range=(0.05, 50.0), n_grid: int = 31):
    """Lee gains whose peak commanded ‖τ‖ equals the finite-time law's on a manoeuvre.

    The manoeuvre is the scenario ``sc`` (trajectory, initial state; ``R0`` (3,3)
    overrides the initial attitude) for ``steps`` steps (default: the scenario's). See the
    module docstring for the procedure. Returns (gains, info) with info = {'scale',
    'peak_torque_finite_time_Nm', 'peak_torque_lee_Nm', 'steps'}. Raises ValueError when
    the target is outside what the scale range reaches.
    """
    from .batch import BatchClosedLoop, BatchState  # batch imports this module

    steps = sc.sim.steps if steps is None else int(steps)
    st1 = BatchState.from_scenario(sc, 1)
    if R0 is not None:
        st1 = BatchState(R=np.asarray(R0, float)[None], b=st1.b, v=st1.v, Omega=st1.Omega)
    ft = BatchClosedLoop(sc, 1).run(st1, steps)
    target = float(ft.max_tau_cmd[0])

    def peaks(scales):
        n = len(scales)
        kR, kW = nominal.diag()
        gains = (kR[:, None] * scales[None, :], kW[:, None] * np.sqrt(scales)[None, :])
        st = BatchState(R=np.repeat(st1.R, n, 0), b=np.repeat(st1.b, n, 0),
                        v=np.repeat(st1.v, n, 0), Omega=np.repeat(st1.Omega, n, 0))
        return BatchClosedLoop(sc, n, attitude='lee', lee_gains=gains).run(st, steps).max_tau_cmd

    def bracket(grid, pk):
        # upward crossings pk[i-1] < target <= pk[i]; the one nearest the nominal gains
        # (s = 1) — very soft gains let the vehicle tumble, and the peak torque of a
        # tumbling flight is not monotone in s
        up = np.flatnonzero((pk[:-1] < target) & (pk[1:] >= target)) + 1
        if up.size == 0:
            raise ValueError(f'match_peak_torque: target peak {target:.4g} N m not bracketed by '
                             f'scales {grid[0]:.3g}..{grid[-1]:.3g} (Lee peaks '
                             f'{pk.min():.4g}..{pk.max():.4g} N m)')
        return int(up[np.argmin(np.abs(np.log(grid[up])))])

    grid = np.geomspace(s_range[0], s_range[1], n_grid)
    pk = peaks(grid)
    i = bracket(grid, pk)
    grid = np.geomspace(grid[i - 1], grid[i], n_grid)
    pk = peaks(grid)
    i = bracket(grid, pk)
    lo, hi = grid[i - 1], grid[i]
    w = (target - pk[i - 1]) / (pk[i] - pk[i - 1]) if pk[i] > pk[i - 1] else 1.0
    s = float(math.exp(math.log(lo) + w * (math.log(hi) - math.log(lo))))
    gains = nominal.scaled(s)
    check = float(peaks(np.array([s]))[0])
    return gains, {'scale': s, 'peak_torque_finite_time_Nm': target,
                   'peak_torque_lee_Nm': check, 'steps': steps,
                   'k_R': list(gains.diag()[0]), 'k_Omega': list(gains.diag()[1])}
