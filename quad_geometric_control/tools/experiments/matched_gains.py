"""Lee–Leok–McClamroch gains matched to the finite-time law's peak torque (an experiment
of qgc-doa and qgc-compare).

"Same peak torque" is defined on a reference manoeuvre — a closed-loop run of a scenario
(its trajectory, its initial state, optionally another initial attitude): the peak of the
commanded ‖τ‖ over the run. The Lee gains are scaled along one curve, k_R = s k_R0,
k_Ω = √s k_Ω0 (which keeps the damping ratio k_Ω/(2√(k_R J)) of the nominal gains), and s
is found so that the Lee law's peak commanded torque equals the finite-time law's on the
same manoeuvre: a log-spaced grid of s in one batch run (per-vehicle gains of
core.laws.lee.BatchLeeLaw), then a second, finer grid in the bracketing cell, then linear
interpolation. The nominal (k_R0, k_Ω0) are core.laws.lee.LEE_NOMINAL.
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ...core.fleet import BatchClosedLoop, BatchState
from ...core.laws.lee import LEE_NOMINAL, LeeGains
from ...core.so3 import exp_so3, quat_wxyz_from_matrix

__all__ = ['match_peak_torque', 'matched_lee_gains']


def match_peak_torque(sc, R0=None, steps: int | None = None, nominal: LeeGains = LEE_NOMINAL,
                      s_range=(0.05, 50.0), n_grid: int = 31):
    """Lee gains whose peak commanded ‖τ‖ equals the finite-time law's on a manoeuvre.

    The manoeuvre is the scenario ``sc`` (trajectory, initial state; ``R0`` (3,3)
    overrides the initial attitude) for ``steps`` steps (default: the scenario's). See the
    module docstring for the procedure. Returns (gains, info) with info = {'scale',
    'peak_torque_finite_time_Nm', 'peak_torque_lee_Nm', 'steps'}. Raises ValueError when
    the target is outside what the scale range reaches.
    """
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


def matched_lee_gains(sc, roll_deg: float = 90.0, seconds: float = 3.0):
    """Lee gains with the finite-time law's peak commanded torque on the reference
    manoeuvre: hover at the reference's start point with a ``roll_deg`` roll error."""
    loop = BatchClosedLoop(sc, 1)
    ref = loop.traj.sample(0.0)
    R_d0 = loop.desired_attitude(ref.b[None], ref.v[None])[0]
    R0 = R_d0 @ exp_so3([math.radians(roll_deg), 0.0, 0.0])
    sim = replace(sc.sim, b0=ref.b.copy(), v0=ref.v.copy(), Omega0=np.zeros(3),
                  quat0_wxyz=quat_wxyz_from_matrix(R0))
    return match_peak_torque(replace(sc, sim=sim), steps=int(round(seconds / sc.sim.h)))
