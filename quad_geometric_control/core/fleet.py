"""The fleet: the offline closed loop on N vehicles at once (sweeps, Monte Carlo, domain of
attraction).

Same sequence, same equations and same per-vehicle state as
:func:`~.closed_loop.run_closed_loop` — guidance sample → position control (eq. 17–21,
analytic or finite-difference Ω_d, s_d with per-vehicle hysteresis) → attitude torque
(finite-time eq. 32, or the Lee–Leok–McClamroch baseline) → mixer (eq. 44, the same priority
saturation) → the plant (:class:`~.plant.vehicle.BatchPlant`, the batched twin of the single
vehicle's ``Plant``: actuators, disturbances, LGVI step eq. 45) — for N vehicles that share one
:class:`~.params.Scenario` (gains, vehicle, reference) and differ in their initial state.
The laws are their batch kernels (:class:`~.laws.position.BatchPositionLaw`,
:class:`~.laws.attitude.BatchFiniteTimeLaw` / :class:`~.laws.lee.BatchLeeLaw`,
:class:`~.laws.mixer.BatchMixer`); this module holds the fleet's state, the run loop and
its results. test/test_fleet.py replays every vehicle through the single-vehicle stages
step by step, to the round-off bound of each stage.

Layout: structure of arrays (core/soa.py): a vector field over the fleet is a (3, N)
array, a matrix field a (3, 3, N) array. The public :class:`BatchState` uses the natural
(N, 3, 3) / (N, 3) shapes.

The reference is shared, so it is sampled once per step (scalar) and broadcast.
A vehicle whose state becomes non-finite, or whose LGVI Newton solve fails, is marked
``diverged`` and frozen (its later samples are not used), instead of aborting the fleet.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np

from .laws.attitude import BatchFiniteTimeLaw, attitude_errors_soa
from .laws.lee import LEE_NOMINAL, BatchLeeLaw
from .laws.mixer import BatchMixer
from .laws.position import BatchPositionLaw
from .params import Scenario
from .plant.vehicle import BatchPlant
from .so3 import matrix_from_quat_wxyz
from .soa import Scratch, dot, principal_angle_soa
from .trajectory import trajectory_from_config
from .types import with_heading

__all__ = ['BatchState', 'BatchResult', 'BatchClosedLoop', 'ATTITUDE_LAWS', 'LOG_FIELDS']

ATTITUDE_LAWS = ('finite_time', 'lee')
#: fields :meth:`BatchClosedLoop.run` can log per step (names as closed_loop.LOG_FIELDS)
LOG_FIELDS = ('b', 'v', 'R', 'Omega', 'R_d', 'Omega_d', 'dOmega_d', 'phi_c', 'f_cmd',
              'tau_cmd', 'f_applied', 'tau_applied', 'rotor_speed', 'Phi', 'pos_err',
              'vel_err', 's_d_branch', 'saturated', 'rotor_speed_plant')


@dataclass(frozen=True)
class BatchState:
    """States of N vehicles, core frame: R (N,3,3) FRD→NED, b (N,3) NED m, v (N,3) NED m/s,
    Omega (N,3) FRD rad/s."""

    R: np.ndarray
    b: np.ndarray
    v: np.ndarray
    Omega: np.ndarray

    @classmethod
    def from_scenario(cls, sc: Scenario, n: int) -> 'BatchState':
        """n copies of the scenario's initial state."""
        R0 = matrix_from_quat_wxyz(sc.sim.quat0_wxyz)
        rep = lambda x: np.repeat(np.asarray(x, float)[None], n, axis=0)  # noqa: E731
        return cls(R=rep(R0), b=rep(sc.sim.b0), v=rep(sc.sim.v0), Omega=rep(sc.sim.Omega0))

    @property
    def n(self) -> int:
        return self.R.shape[0]


@dataclass
class BatchResult:
    """Outcome of :meth:`BatchClosedLoop.run` (N vehicles, steps+1 control instants).

    final : BatchState after the last integrated step. t : (steps+1,) s.
    log : {field: (steps+1, N, ...)} for the requested fields.
    max_f_cmd (N,) N, max_tau_cmd (N,) N·m (peak commanded ‖τ‖), max_tau_applied (N,).
    Phi0, Phi_final (N,) rad; pos_err_final (N,) m.
    last_bad_Phi, last_bad_pos (N,) int: last sample index at which Φ ≥ Phi_tol (resp.
    ‖b̃‖ ≥ pos_tol), −1 if never; diverged (N,) bool; switches (N,) s_d branch switches.
    """

    final: BatchState
    t: np.ndarray
    log: dict = field(default_factory=dict)
    max_f_cmd: np.ndarray = None
    max_tau_cmd: np.ndarray = None
    max_tau_applied: np.ndarray = None
    Phi0: np.ndarray = None
    Phi_final: np.ndarray = None
    pos_err_final: np.ndarray = None
    last_bad_Phi: np.ndarray = None
    last_bad_pos: np.ndarray = None
    diverged: np.ndarray = None
    switches: np.ndarray = None
    Phi_tol: float = math.radians(1.0)
    pos_tol: float = 0.05

    def converged(self) -> np.ndarray:
        """(N,) bool: Φ < Phi_tol and ‖b̃‖ < pos_tol at the last sample and not diverged."""
        n = len(self.t) - 1
        return (~self.diverged) & (self.last_bad_Phi < n) & (self.last_bad_pos < n)

    def convergence_time(self) -> np.ndarray:
        """(N,) s: first time after which both tolerances hold to the end (NaN if never)."""
        k = np.maximum(self.last_bad_Phi, self.last_bad_pos) + 1
        out = self.t[np.minimum(k, len(self.t) - 1)].copy()
        out[~self.converged()] = np.nan
        return out


# ------------------------------------------------------------------------------ the loop
class BatchClosedLoop:
    """The closed loop of one scenario, vectorised over N vehicles.

    Parameters
    ----------
    sc : Scenario shared by every vehicle (vehicle, gains, s_d / Ω_d methods, h, reference).
    n : number of vehicles N.
    attitude : 'finite_time' (eq. 32, gains sc.attitude) or 'lee' (core/laws/lee.py).
    lee_gains : LeeGains, or a pair (k_R, k_Ω) of arrays broadcastable to (3, N) — per-vehicle
        gains, used by tools/experiments/matched_gains.py to scan gains in one run.
    trajectory : optional override of the scenario's reference (a core Trajectory).

    Per-vehicle state between steps: the s_d branch (hysteresis) and, for
    'finite_difference', the previous R_d and Ω_d — exactly what PositionController keeps.
    """

    def __init__(self, sc: Scenario, n: int, attitude: str = 'finite_time',
                 lee_gains=LEE_NOMINAL, trajectory=None):
        if attitude not in ATTITUDE_LAWS:
            raise ValueError(f'attitude must be one of {ATTITUDE_LAWS}, got {attitude!r}')
        if int(n) < 1:
            raise ValueError(f'n must be >= 1, got {n}')
        self.sc, self.n, self.attitude = sc, int(n), attitude
        veh = sc.vehicle
        self.m, self.g, self.h = float(veh.mass), float(veh.g), float(sc.sim.h)
        self.J = np.asarray(veh.J, dtype=float)
        self.pg, self.ag = sc.position, sc.attitude
        self.kR, self.kW = BatchLeeLaw.gain_arrays(lee_gains, self.n)
        self.traj = trajectory if trajectory is not None else trajectory_from_config(sc.trajectory)
        self.mixer = BatchMixer(veh.rotor)
        self.reset()

    def reset(self) -> None:
        """Forget the s_d branches and the finite-difference history (all vehicles): new
        law kernels on a new scratch."""
        self._ws = Scratch(self.n)
        self.position = BatchPositionLaw(self.m, self.g, self.pg, self.h, self.n, self._ws)
        if self.attitude == 'finite_time':
            self.attitude_law = BatchFiniteTimeLaw(self.J, self.ag, self._ws)
        else:
            self.attitude_law = BatchLeeLaw(self.J, (self.kR, self.kW), self.n, self._ws)
        # the simulated vehicles (core/plant: actuators, disturbances, LGVI), in this
        # kernel's scratch; a block kernel gets its own (_block_kernel)
        self.plant = BatchPlant.from_scenario(self.sc, self.n, ws=self._ws)

    @property
    def branch(self) -> np.ndarray:
        """(N,) the s_d branch of every vehicle (0 primary, 1 fallback)."""
        return self.position.branch

    @property
    def switches(self) -> np.ndarray:
        """(N,) s_d branch switches so far."""
        return self.position.switches

    # -- driver ----------------------------------------------------------------------
    def desired_attitude(self, b, v, t: float = 0.0, R=None, Omega=None) -> np.ndarray:
        """R_d (N, 3, 3) that eq. (17)–(21) give at time t for positions b and velocities
        v (N, 3), NED; R (N,3,3), Omega (N,3) default to hover (I, 0) and matter only for
        the 'body' s_d. Uses a fresh s_d branch (primary) and leaves this loop's state
        untouched."""
        n = self.n
        law = BatchPositionLaw(self.m, self.g, self.pg, self.h, n)
        R = np.repeat(np.eye(3)[None], n, 0) if R is None else np.asarray(R, float)
        W = np.zeros((n, 3)) if Omega is None else np.asarray(Omega, float)
        ref = with_heading(self.traj.sample(t), self.pg.default_yaw)
        R_d = law.update(np.ascontiguousarray(np.transpose(R, (1, 2, 0))),
                         np.ascontiguousarray(np.asarray(b, float).T),
                         np.ascontiguousarray(np.asarray(v, float).T),
                         np.ascontiguousarray(W.T), ref)[2]
        return np.transpose(R_d, (2, 0, 1)).copy()

    def _block_kernel(self, lo: int, hi: int) -> 'BatchClosedLoop':
        """A shallow copy that runs vehicles lo … hi−1 (its own s_d / history state)."""
        ker = copy.copy(self)
        ker.n = hi - lo
        if self.kR.shape[1] > 1:
            ker.kR, ker.kW = self.kR[:, lo:hi], self.kW[:, lo:hi]
        ker.reset()
        return ker

    def run(self, state0: BatchState, steps: int | None = None, log_fields=(),
            Phi_tol: float = math.radians(1.0), pos_tol: float = 0.05,
            progress=None, block: int = 10000) -> BatchResult:
        """Simulate ``steps`` steps (default: the scenario's) from ``state0``.

        Control instants t_k = k h, k = 0 … steps; the command at t_steps is computed (and
        logged) but not integrated, as in run_closed_loop. ``log_fields``: names from
        :data:`LOG_FIELDS` to keep per step (memory: (steps+1)·N·size). ``Phi_tol`` (rad),
        ``pos_tol`` (m): thresholds of BatchResult.last_bad_*. ``progress``: callable(k, n).
        ``block``: vehicles per block; each step runs the fleet block by block, which keeps
        the temporaries of a 10⁵-vehicle fleet to a size the memory system handles well
        (10⁴ is the measured optimum here: smaller blocks pay numpy's per-call overhead
        more often, larger ones run slower per element; docs/performance.md).
        """
        n = self.n
        if state0.n != n:
            raise ValueError(f'state0 holds {state0.n} vehicles, this loop {n}')
        bad = [x for x in log_fields if x not in LOG_FIELDS]
        if bad:
            raise ValueError(f'log_fields: unknown {bad}; choose from {LOG_FIELDS}')
        self.reset()
        steps = self.sc.sim.steps if steps is None else int(steps)
        h = self.h
        R = np.asarray(state0.R, float)
        b, v, W = (np.asarray(x, float) for x in (state0.b, state0.v, state0.Omega))
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(b)) and np.all(np.isfinite(v))
                and np.all(np.isfinite(W))):
            raise ValueError('state0 must be finite')
        block = max(1, int(block))
        edges = list(range(0, n, block)) + [n]
        blocks = []
        for lo, hi in zip(edges[:-1], edges[1:]):
            blocks.append([lo, hi, self._block_kernel(lo, hi),
                           np.ascontiguousarray(np.transpose(R[lo:hi], (1, 2, 0))),
                           np.ascontiguousarray(b[lo:hi].T), np.ascontiguousarray(v[lo:hi].T),
                           np.ascontiguousarray(W[lo:hi].T)])
        shapes = {'b': (3,), 'v': (3,), 'R': (3, 3), 'Omega': (3,), 'R_d': (3, 3),
                  'Omega_d': (3,), 'dOmega_d': (3,), 'phi_c': (3,), 'f_cmd': (),
                  'tau_cmd': (3,), 'f_applied': (), 'tau_applied': (3,), 'rotor_speed': (4,),
                  'Phi': (), 'pos_err': (3,), 'vel_err': (3,), 's_d_branch': (),
                  'saturated': (), 'rotor_speed_plant': (4,)}
        log = {k: np.zeros((steps + 1, n) + shapes[k]) for k in log_fields}
        res = BatchResult(final=None, t=np.arange(steps + 1) * h, log=log,
                          max_f_cmd=np.full(n, -np.inf), max_tau_cmd=np.zeros(n),
                          max_tau_applied=np.zeros(n), last_bad_Phi=np.full(n, -1),
                          last_bad_pos=np.full(n, -1), diverged=np.zeros(n, dtype=bool),
                          Phi0=np.zeros(n), Phi_final=np.zeros(n), pos_err_final=np.zeros(n),
                          Phi_tol=Phi_tol, pos_tol=pos_tol)
        for k in range(steps + 1):
            ref = with_heading(self.traj.sample(k * h), self.pg.default_yaw)
            for blk in blocks:
                self._step_block(blk, ref, k, steps, res)
            if progress is not None:
                progress(k, steps)
        res.switches = np.concatenate([blk[2].switches for blk in blocks])
        res.final = BatchState(
            R=np.concatenate([np.transpose(blk[3], (2, 0, 1)) for blk in blocks]),
            b=np.concatenate([blk[4].T for blk in blocks]),
            v=np.concatenate([blk[5].T for blk in blocks]),
            Omega=np.concatenate([blk[6].T for blk in blocks]))
        return res

    @staticmethod
    def _step_block(blk, ref, k: int, steps: int, res: BatchResult) -> None:
        """Control (and, unless k == steps, integrate) one block at t_k; update ``res``."""
        lo, hi, ker, R, b, v, W = blk
        phi, f, R_d, Omega_d, dOmega_d = ker.position.update(R, b, v, W, ref)
        Q, QtWd, QtdWd = attitude_errors_soa(R, R_d, Omega_d, dOmega_d, ker._ws)
        tau = ker.attitude_law.torque(Q, W, QtWd, QtdWd)
        div = res.diverged[lo:hi]
        bad = ~np.isfinite(f + tau[0] + tau[1] + tau[2])
        if bad.any():
            div |= bad
            f = np.where(bad, 0.0, f)
            tau = np.where(bad, 0.0, tau)
        wsq, _, _, sat = ker.mixer.mix(f, tau)
        w_plant = ker.plant.rotor_speed if 'rotor_speed_plant' in res.log else None  # at t_k
        fa, taua = ker.plant.actuate(f, tau, wsq)  # the wrench the actuators produce
        Phi = principal_angle_soa(Q)
        bt = b - ref.b[:, None]
        pe = np.sqrt(dot(bt, bt))
        if div.any():
            ok = ~div
            f, Phi, pe = np.where(ok, f, -np.inf), np.where(ok, Phi, 0.0), np.where(ok, pe, 0.0)
            tau, taua = np.where(ok, tau, 0.0), np.where(ok, taua, 0.0)
        np.maximum(res.max_f_cmd[lo:hi], f, out=res.max_f_cmd[lo:hi])
        np.maximum(res.max_tau_cmd[lo:hi], np.sqrt(dot(tau, tau)), out=res.max_tau_cmd[lo:hi])
        np.maximum(res.max_tau_applied[lo:hi], np.sqrt(dot(taua, taua)),
                   out=res.max_tau_applied[lo:hi])
        res.last_bad_Phi[lo:hi][~(Phi < res.Phi_tol)] = k
        res.last_bad_pos[lo:hi][~(pe < res.pos_tol)] = k
        if k == 0:
            res.Phi0[lo:hi] = Phi
        if k == steps:
            res.Phi_final[lo:hi] = Phi
            res.pos_err_final[lo:hi] = pe
        if res.log:
            row = {'b': b, 'v': v, 'R': R, 'Omega': W, 'R_d': R_d, 'Omega_d': Omega_d,
                   'dOmega_d': dOmega_d, 'phi_c': phi, 'f_cmd': f, 'tau_cmd': tau,
                   'f_applied': fa, 'tau_applied': taua, 'rotor_speed': np.sqrt(wsq),
                   'Phi': Phi, 'pos_err': bt, 'vel_err': v - ref.v[:, None],
                   's_d_branch': ker.position.branch, 'saturated': sat,
                   'rotor_speed_plant': np.full((4, hi - lo), np.nan) if w_plant is None
                   else w_plant}
            for name, arr in res.log.items():
                x = row[name]
                arr[k, lo:hi] = (np.moveaxis(x, tuple(range(x.ndim - 1)), tuple(range(1, x.ndim)))
                                 if x.ndim > 1 else x)
        if k == steps:
            return
        R, b, v, W, failed = ker.plant.integrate(R, b, v, W)
        newly = failed | ~np.isfinite(dot(b, b) + dot(v, v) + dot(W, W) + R[0, 0])
        if newly.any():
            div |= newly
            # freeze a diverged vehicle at a benign hover so it cannot poison the rest
            R[:, :, newly] = np.eye(3)[:, :, None]
            b[:, newly], v[:, newly], W[:, newly] = 0.0, 0.0, 0.0
        blk[3:] = [R, b, v, W]
