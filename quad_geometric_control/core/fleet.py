"""The fleet: the offline closed loop on N vehicles at once (sweeps, Monte Carlo, domain of
attraction).

Same sequence, same equations and same per-vehicle state as
:func:`~.closed_loop.run_closed_loop` — guidance sample → position control (eq. 17–21,
analytic or finite-difference Ω_d, s_d with per-vehicle hysteresis) → attitude torque
(finite-time eq. 32, or the Lee–Leok–McClamroch baseline) → mixer (eq. 44, the same priority
saturation) → implicit (or explicit) LGVI step (eq. 45) — for N vehicles that share one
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
from .lgvi import LGVI
from .params import Scenario
from .so3 import matrix_from_quat_wxyz
from .soa import Scratch, dot, principal_angle_soa
from .trajectory import trajectory_from_config
from .types import with_heading

__all__ = ['BatchState', 'BatchResult', 'BatchClosedLoop', 'ATTITUDE_LAWS', 'LOG_FIELDS']

ATTITUDE_LAWS = ('finite_time', 'lee')
#: fields :meth:`BatchClosedLoop.run` can log per step (names as closed_loop.LOG_FIELDS)
LOG_FIELDS = ('b', 'v', 'R', 'Omega', 'R_d', 'Omega_d', 'dOmega_d', 'phi_c', 'f_cmd',
              'tau_cmd', 'f_applied', 'tau_applied', 'rotor_speed', 'Phi', 'pos_err',
              'vel_err', 's_d_branch', 'saturated')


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
        self._Jd = self._diag_or_none(self.J)  # the LGVI step's
        self.pg, self.ag = sc.position, sc.attitude
        self.kR, self.kW = BatchLeeLaw.gain_arrays(lee_gains, self.n)
        self.traj = trajectory if trajectory is not None else trajectory_from_config(sc.trajectory)
        self.mixer = BatchMixer(veh.rotor)
        plant = LGVI(veh.mass, veh.J, sc.sim.h, g=veh.g, method=sc.sim.integrator)
        self.plant = plant
        self._ldl = plant._ldl
        self.reset()

    @staticmethod
    def _diag_or_none(M):
        return np.diag(M).copy() if np.count_nonzero(M - np.diag(np.diag(M))) == 0 else None

    def reset(self) -> None:
        """Forget the s_d branches and the finite-difference history (all vehicles): new
        law kernels on a new scratch."""
        self._ws = Scratch(self.n)
        self.position = BatchPositionLaw(self.m, self.g, self.pg, self.h, self.n, self._ws)
        if self.attitude == 'finite_time':
            self.attitude_law = BatchFiniteTimeLaw(self.J, self.ag, self._ws)
        else:
            self.attitude_law = BatchLeeLaw(self.J, (self.kR, self.kW), self.n, self._ws)
        self._parity = 0  # which of two buffer sets the next LGVI step writes the state to

    @property
    def branch(self) -> np.ndarray:
        """(N,) the s_d branch of every vehicle (0 primary, 1 fallback)."""
        return self.position.branch

    @property
    def switches(self) -> np.ndarray:
        """(N,) s_d branch switches so far."""
        return self.position.switches

    def _lgvi(self, R, b, v, W, f, tau):
        """Eq. (45) for every vehicle (LGVI.step, component-wise); returns the new state
        and a (N,) mask of vehicles whose implicit solve failed.

        The new state is written to one of two aligned buffer sets, alternating per call
        (the caller still reads the old state while the new one is formed), and the Newton
        iteration of a diagonal J works in aligned scratch with ``out=``: the same
        operations in the same order as the expressions of LGVI.step, bit for bit."""
        h, J, pl, ws = self.h, self.J, self.plant, self._ws
        mul, add, sub = np.multiply, np.add, np.subtract
        par = self._parity
        self._parity ^= 1
        Rn, bn, vn, Wn = (ws.m(f'R{par}'), ws.v(f'b{par}'), ws.v(f'v{par}'), ws.v(f'W{par}'))
        if self._Jd is not None:
            p = mul(self._Jd[:, None], W, out=ws.v('p'))
        else:
            p = J @ W
        failed = np.zeros(self.n, dtype=bool)
        X = ws.m('X')
        if pl._implicit and pl._2j[1] == 0.0 and pl._2j[2] == 0.0 and pl._2j[4] == 0.0:
            # diagonal J: G and its Jacobian without the zero products; the nine products
            # f_i a_j of the residual are the ones the Jacobian needs (f_i a_j = a_j f_i)
            m00, _, _, m11, _, m22 = pl._2j
            A = mul(h, p, out=ws.v('a'))
            a0, a1, a2 = A
            F, Fn = ws.v('f'), ws.v('fn')
            mul(0.5 * h, W, out=F)
            t, u = ws.s('t'), ws.s('u')
            tol = np.abs(a0, out=ws.s('tol'))
            np.maximum(tol, np.abs(a1, out=t), out=tol)
            np.maximum(tol, np.abs(a2, out=t), out=tol)
            tol *= pl.newton_tol
            active = np.ones(self.n, dtype=bool)
            it = 0
            S, gmax = ws.s('S'), ws.s('gmax')
            P00, P11, P22 = ws.s('P00'), ws.s('P11'), ws.s('P22')
            Q01, Q02, Q10, Q12, Q20, Q21 = (ws.s('Q01'), ws.s('Q02'), ws.s('Q10'), ws.s('Q12'),
                                            ws.s('Q20'), ws.s('Q21'))
            G0, G1, G2 = ws.s('G0'), ws.s('G1'), ws.s('G2')
            D00, D11, D22 = ws.s('D00'), ws.s('D11'), ws.s('D22')
            C00, C01, C02, DET = ws.s('C00'), ws.s('C01'), ws.s('C02'), ws.s('DET')
            while True:
                f0, f1, f2 = F
                # s = f0 a0 + f1 a1 + f2 a2
                mul(f0, a0, out=P00)
                mul(f1, a1, out=P11)
                mul(f2, a2, out=P22)
                add(P00, P11, out=S)
                S += P22
                # g0 = a0 + a1 f2 − a2 f1 + f0 (s − m00), and cyclically
                mul(a1, f2, out=Q21)
                mul(a2, f1, out=Q12)
                mul(a2, f0, out=Q02)
                mul(a0, f2, out=Q20)
                mul(a0, f1, out=Q10)
                mul(a1, f0, out=Q01)
                for G, a_, qp, qm, fi, mii in ((G0, a0, Q21, Q12, f0, m00),
                                                (G1, a1, Q02, Q20, f1, m11),
                                                (G2, a2, Q10, Q01, f2, m22)):
                    add(a_, qp, out=G)
                    G -= qm
                    sub(S, mii, out=t)
                    t *= fi
                    G += t
                # ‖G‖_∞ ≤ tol (a NaN residual never converges, as in _newton_cayley)
                np.abs(G0, out=gmax)
                np.maximum(gmax, np.abs(G1, out=t), out=gmax)
                np.maximum(gmax, np.abs(G2, out=t), out=gmax)
                active &= ~(gmax <= tol)
                if not active.any():
                    break
                if it >= pl.newton_max_iter:
                    failed = active.copy()
                    break
                # Jacobian: d_ii = s + f_i a_i − m_ii; off-diagonal in place of the products
                add(S, P00, out=D00)
                D00 -= m00
                add(S, P11, out=D11)
                D11 -= m11
                add(S, P22, out=D22)
                D22 -= m22
                d00, d11, d22 = D00, D11, D22
                d01 = sub(Q01, a2, out=Q01)
                d02 = add(Q02, a1, out=Q02)
                d10 = add(Q10, a2, out=Q10)
                d12 = sub(Q12, a0, out=Q12)
                d20 = sub(Q20, a1, out=Q20)
                d21 = add(Q21, a0, out=Q21)
                mul(d11, d22, out=C00)
                C00 -= mul(d12, d21, out=t)
                mul(d02, d21, out=C01)
                C01 -= mul(d01, d22, out=t)
                mul(d01, d12, out=C02)
                C02 -= mul(d02, d11, out=t)
                mul(d00, C00, out=DET)
                DET += mul(d10, C01, out=t)
                DET += mul(d20, C02, out=t)
                with np.errstate(divide='ignore', invalid='ignore'):
                    k = np.where(active, np.divide(-1.0, DET, out=t), 0.0)  # converged stay
                n0, n1, n2 = Fn
                # n0 = f0 + k (c00 g0 + c01 g1 + c02 g2)
                mul(C00, G0, out=n0)
                n0 += mul(C01, G1, out=t)
                n0 += mul(C02, G2, out=t)
                n0 *= k
                add(f0, n0, out=n0)
                # n1 = f1 + k ((d12 d20 − d10 d22) g0 + (d00 d22 − d02 d20) g1
                #              + (d02 d10 − d00 d12) g2), n2 likewise
                for nn, fi, terms in (
                        (n1, f1, ((d12, d20, d10, d22, G0), (d00, d22, d02, d20, G1),
                                  (d02, d10, d00, d12, G2))),
                        (n2, f2, ((d10, d21, d11, d20, G0), (d01, d20, d00, d21, G1),
                                  (d00, d11, d01, d10, G2)))):
                    for j, (x1, y1, x2, y2, G) in enumerate(terms):
                        dst = nn if j == 0 else u
                        mul(x1, y1, out=dst)
                        dst -= mul(x2, y2, out=t)
                        dst *= G
                        if j:
                            nn += u
                    nn *= k
                    add(fi, nn, out=nn)
                F, Fn = Fn, F
                it += 1
            self.last_newton_iterations = it
            f0, f1, f2 = F
            # _cayley_increment: X = k2 (f^ + f^f^), k2 = 2/(1 + fᵀf)
            q00, q11, q22 = mul(f0, f0, out=P00), mul(f1, f1, out=P11), mul(f2, f2, out=P22)
            t2 = add(q00, q11, out=S)
            t2 += q22
            k2 = add(1.0, t2, out=gmax)
            np.divide(2.0, k2, out=k2)
            s01, s02, s12 = mul(f0, f1, out=Q01), mul(f0, f2, out=Q02), mul(f1, f2, out=Q12)
            for (i, j), (x, op, y) in zip(
                    ((0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2), (2, 0), (2, 1), (2, 2)),
                    ((q00, sub, t2), (s01, sub, f2), (s02, add, f1), (s01, add, f2),
                     (q11, sub, t2), (s12, sub, f0), (s02, sub, f1), (s12, add, f0),
                     (q22, sub, t2))):
                op(x, y, out=X[i, j])
                X[i, j] *= k2
        elif pl._implicit:
            m00, m01, m02, m11, m12, m22 = pl._2j
            a0, a1, a2 = h * p
            f0, f1, f2 = 0.5 * h * W
            tol = pl.newton_tol * np.maximum(np.maximum(np.abs(a0), np.abs(a1)), np.abs(a2))
            active = np.ones(self.n, dtype=bool)
            it = 0
            while True:
                s = f0 * a0 + f1 * a1 + f2 * a2
                g0 = a0 + a1 * f2 - a2 * f1 + f0 * s - (m00 * f0 + m01 * f1 + m02 * f2)
                g1 = a1 + a2 * f0 - a0 * f2 + f1 * s - (m01 * f0 + m11 * f1 + m12 * f2)
                g2 = a2 + a0 * f1 - a1 * f0 + f2 * s - (m02 * f0 + m12 * f1 + m22 * f2)
                gmax = np.abs(g0)
                np.maximum(gmax, np.abs(g1), out=gmax)
                np.maximum(gmax, np.abs(g2), out=gmax)
                active &= ~(gmax <= tol)
                if not active.any():
                    break
                if it >= pl.newton_max_iter:
                    failed = active.copy()
                    break
                d00 = s + f0 * a0 - m00
                d11 = s + f1 * a1 - m11
                d22 = s + f2 * a2 - m22
                d01 = f0 * a1 - a2 - m01
                d02 = f0 * a2 + a1 - m02
                d10 = f1 * a0 + a2 - m01
                d12 = f1 * a2 - a0 - m12
                d20 = f2 * a0 - a1 - m02
                d21 = f2 * a1 + a0 - m12
                c00 = d11 * d22 - d12 * d21
                c01 = d02 * d21 - d01 * d22
                c02 = d01 * d12 - d02 * d11
                det = d00 * c00 + d10 * c01 + d20 * c02
                with np.errstate(divide='ignore', invalid='ignore'):
                    k = np.where(active, -1.0 / det, 0.0)  # converged vehicles stay put
                n0 = f0 + k * (c00 * g0 + c01 * g1 + c02 * g2)
                n1 = f1 + k * ((d12 * d20 - d10 * d22) * g0 + (d00 * d22 - d02 * d20) * g1
                               + (d02 * d10 - d00 * d12) * g2)
                n2 = f2 + k * ((d10 * d21 - d11 * d20) * g0 + (d01 * d20 - d00 * d21) * g1
                               + (d00 * d11 - d01 * d10) * g2)
                f0, f1, f2 = n0, n1, n2
                it += 1
            self.last_newton_iterations = it
            q00, q11, q22 = f0 * f0, f1 * f1, f2 * f2
            t2 = q00 + q11 + q22
            k2 = 2.0 / (1.0 + t2)
            s01, s02, s12 = f0 * f1, f0 * f2, f1 * f2
            for (i, j), val in zip(((0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2), (2, 0),
                                    (2, 1), (2, 2)),
                                   (q00 - t2, s01 - f2, s02 + f1, s01 + f2, q11 - t2, s12 - f0,
                                    s02 - f1, s12 + f0, q22 - t2)):
                np.multiply(k2, val, out=X[i, j])
        else:
            p0, p1, p2 = h * W
            th2 = p0 * p0 + p1 * p1 + p2 * p2
            small = th2 < 1e-12
            safe = np.where(small, 1.0, th2)
            th = np.sqrt(safe)
            ca = np.where(small, 1.0 - th2 / 6.0, np.sin(th) / th)
            cb = np.where(small, 0.5 - th2 / 24.0, 2.0 * np.sin(0.5 * th) ** 2 / safe)
            X[0, 0], X[0, 1], X[0, 2] = cb * (p0 * p0 - th2), -ca * p2 + cb * p0 * p1, \
                ca * p1 + cb * p0 * p2
            X[1, 0], X[1, 1], X[1, 2] = ca * p2 + cb * p0 * p1, cb * (p1 * p1 - th2), \
                -ca * p0 + cb * p1 * p2
            X[2, 0], X[2, 1], X[2, 2] = -ca * p1 + cb * p0 * p2, ca * p0 + cb * p1 * p2, \
                cb * (p2 * p2 - th2)
        # R_{k+1} = R + R X; v_{k+1} = v − (h f/m) R_{k+1} e3 + h g e3; b_{k+1} = b + h v
        add(R, np.einsum('ikn,kjn->ijn', R, X, out=ws.m('RX')), out=Rn)
        t = ws.s('t')
        mul(h, f, out=t)
        t /= self.m
        sub(v, mul(t, Rn[:, 2], out=vn), out=vn)
        vn[2] += h * self.g
        mul(h, v, out=bn)
        add(b, bn, out=bn)
        # Π_{k+1} = p + (Xᵀp + h τ), then Ω_{k+1} = J⁻¹Π by the LDLᵀ constants
        q = np.einsum('kjn,kn->jn', X, p, out=ws.v('q'))
        q += mul(h, tau, out=ws.v('htau'))
        add(p, q, out=q)
        l10, l20, l21, u01, u02, u11, u12, u22, u00 = self._ldl
        y1, u = ws.s('y1'), ws.s('u')
        sub(q[1], mul(l10, q[0], out=u), out=y1)
        # Wn[2] = (q2 − l20 q0 − l21 y1)/u22, Wn[1] = (y1 − u12 Wn[2])/u11,
        # Wn[0] = (q0 − u01 Wn[1] − u02 Wn[2])/u00
        sub(q[2], mul(l20, q[0], out=u), out=Wn[2])
        Wn[2] -= mul(l21, y1, out=u)
        Wn[2] /= u22
        sub(y1, mul(u12, Wn[2], out=u), out=Wn[1])
        Wn[1] /= u11
        sub(q[0], mul(u01, Wn[1], out=u), out=Wn[0])
        Wn[0] -= mul(u02, Wn[2], out=u)
        Wn[0] /= u00
        return Rn, bn, vn, Wn, failed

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
                  'saturated': ()}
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
        wsq, fa, taua, sat = ker.mixer.mix(f, tau)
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
                   's_d_branch': ker.position.branch, 'saturated': sat}
            for name, arr in res.log.items():
                x = row[name]
                arr[k, lo:hi] = (np.moveaxis(x, tuple(range(x.ndim - 1)), tuple(range(1, x.ndim)))
                                 if x.ndim > 1 else x)
        if k == steps:
            return
        R, b, v, W, failed = ker._lgvi(R, b, v, W, fa, taua)
        newly = failed | ~np.isfinite(dot(b, b) + dot(v, v) + dot(W, W) + R[0, 0])
        if newly.any():
            div |= newly
            # freeze a diverged vehicle at a benign hover so it cannot poison the rest
            R[:, :, newly] = np.eye(3)[:, :, None]
            b[:, newly], v[:, newly], W[:, newly] = 0.0, 0.0, 0.0
        blk[3:] = [R, b, v, W]
