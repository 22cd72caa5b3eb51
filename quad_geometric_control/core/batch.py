"""The offline closed loop on N vehicles at once (sweeps, Monte Carlo, domain of attraction).

Same sequence, same equations and same per-vehicle state as
:func:`~.closed_loop.run_closed_loop` — guidance sample → position control (eq. 17–21,
analytic or finite-difference Ω_d, s_d with per-vehicle hysteresis) → attitude torque
(finite-time eq. 32, or the Lee–Leok–McClamroch baseline) → mixer (eq. 44, the same priority
saturation) → the plant (core/plant ``BatchPlant``, the batched twin of the single vehicle's
``Plant``: actuators, disturbances, LGVI step eq. 45) — for N vehicles that share one
:class:`~.params.Scenario` (gains, vehicle, reference) and differ in their initial state.
Tests check every vehicle against the single-vehicle path to 1e-9.

Layout: structure of arrays. Inside, a vector field over the fleet is a (3, N) array and a
matrix field a (3, 3, N) array, so that every component is one contiguous (N,) row and the
algebra is written out component-wise (a handful of numpy calls per formula, no Python loop
over vehicles, no batched ``np.linalg`` calls, whose per-matrix overhead dominates at 3×3).
The public :class:`BatchState` uses the natural (N, 3, 3) / (N, 3) shapes.

The reference is shared, so it is sampled once per step (scalar) and broadcast.
A vehicle whose state becomes non-finite, or whose LGVI Newton solve fails, is marked
``diverged`` and frozen (its later samples are not used), instead of aborting the fleet.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np

from .closed_loop import with_heading
from .lee_control import LEE_NOMINAL, LeeGains
from .plant.vehicle import BatchPlant
from .mixer import Mixer
from .params import Scenario
from .so3 import matrix_from_quat_wxyz
from .trajectory import trajectory_from_config

__all__ = ['BatchState', 'BatchResult', 'BatchClosedLoop', 'ATTITUDE_LAWS', 'LOG_FIELDS',
           'principal_angle_soa', 'rotation_log_soa']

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


# --------------------------------------------------------------------------- SoA algebra
def _dot(a, b):
    """a·b per vehicle, (3, N) × (3, N) → (N,). einsum's fused loops are 2–5× faster here
    than the written-out sums (one pass, no temporaries; measured in docs/performance.md)."""
    return np.einsum('in,in->n', a, b)


def _cross(a, b):
    out = np.empty((3, max(a.shape[1], b.shape[1])))
    np.subtract(a[1] * b[2], a[2] * b[1], out=out[0])
    np.subtract(a[2] * b[0], a[0] * b[2], out=out[1])
    np.subtract(a[0] * b[1], a[1] * b[0], out=out[2])
    return out


def _ones_cross(r):
    """𝟙 × r = (r2 − r1, r0 − r2, r1 − r0), 𝟙 = (1, 1, 1) (Prop. 1, eq. 22)."""
    out = np.empty_like(r)
    np.subtract(r[2], r[1], out=out[0])
    np.subtract(r[0], r[2], out=out[1])
    np.subtract(r[1], r[0], out=out[2])
    return out


def _matvec(M, x):
    """(M x)_i = Σ_j M_ij x_j for M (3,3,N), x (3,N)."""
    return np.einsum('ijn,jn->in', M, x)


def _matTvec(M, x):
    """(Mᵀ x)_j = Σ_k M_kj x_k."""
    return np.einsum('kjn,kn->jn', M, x)


def _matmul(A, B):
    """(A B)_ij = Σ_k A_ik B_kj for (3,3,N) fields."""
    return np.einsum('ikn,kjn->ijn', A, B)


def _matTmat(A, B):
    """(Aᵀ B)_ij = Σ_k A_ki B_kj."""
    return np.einsum('kin,kjn->ijn', A, B)


def _unit_derivs(u, du, ddu):
    """r = u/‖u‖ and its first two time derivatives (position_control.unit_vector_derivs)."""
    inv = 1.0 / np.sqrt(_dot(u, u))
    r = u * inv
    dn = _dot(r, du)
    dr = r * dn                     # dr = (du − r dn)/‖u‖, in place
    np.subtract(du, dr, out=dr)
    dr *= inv
    ddn = _dot(dr, du)
    ddn += _dot(r, ddu)
    ddr = (2.0 * dn) * dr           # ddr = (ddu − 2 dn dr − r ddn)/‖u‖, in place
    np.subtract(ddu, ddr, out=ddr)
    ddr -= r * ddn
    ddr *= inv
    return r, dr, ddr


def _aligned_empty(lead, n):
    """Empty, C-contiguous float64 array of shape lead + (n,) that starts on a 64-byte
    boundary (so does every (n,) row when n is a multiple of 8, e.g. blocks of 10⁴).

    numpy's allocator (malloc) aligns to 16 bytes only; an elementwise add, subtract or
    multiply whose *output* is not 64-byte aligned runs at about half speed on this machine
    (AVX2 stores split across cache lines: 4.5 vs 2.3 µs for 10⁴ doubles), so the hot
    kernels write into such buffers with ``out=`` (docs/performance.md, Batch core).
    """
    count = n
    for d in lead:
        count *= d
    buf = np.empty(count + 8)
    off = (-buf.ctypes.data % 64) // 8
    return buf[off:off + count].reshape(tuple(lead) + (n,))


class _Scratch:
    """Named, 64-byte-aligned work arrays of one block kernel, allocated on first use and
    reused every step: ``ws.s('x')`` (n,), ``ws.v('x')`` (3, n), ``ws.m('x')`` (3, 3, n).
    A name is one buffer: whatever is written there is valid until the name is reused.

    The buffers are carved out of a few large slabs (mmap-sized), not allocated one by
    one: ~80 kB arrays that live for the whole run in the middle of malloc's heap make
    glibc trim and re-fault the heap top under the step's own temporaries (~700 instead
    of ~250 minor page faults per step at N = 10⁴, +0.5 ms)."""

    __slots__ = ('n', '_b', '_slab', '_used')
    _SLAB_ROWS = 96  # (n,) rows per slab

    def __init__(self, n: int):
        self.n, self._b, self._slab, self._used = n, {}, None, 0

    def _new(self, name, lead):
        rows = 1
        for d in lead:
            rows *= d
        step = -(-self.n // 8) * 8  # keep every buffer's start 64-byte aligned
        need = (rows - 1) * self.n + step if rows > 1 else step
        need = -(-need // 8) * 8
        if self._slab is None or self._used + need > self._slab.size:
            self._slab = _aligned_empty((), max(need, self._SLAB_ROWS * step))
            self._used = 0
        b = self._slab[self._used:self._used + rows * self.n].reshape(tuple(lead) + (self.n,))
        self._used += need
        self._b[name] = b
        return b

    def s(self, name):
        b = self._b.get(name)
        return b if b is not None else self._new(name, ())

    def v(self, name):
        b = self._b.get(name)
        return b if b is not None else self._new(name, (3,))

    def m(self, name):
        b = self._b.get(name)
        return b if b is not None else self._new(name, (3, 3))


def _cross_into(a, b, out, t):
    """a × b into out (3, N), t an (N,) scratch row; as _cross, bit for bit."""
    np.multiply(a[1], b[2], out=out[0])
    out[0] -= np.multiply(a[2], b[1], out=t)
    np.multiply(a[2], b[0], out=out[1])
    out[1] -= np.multiply(a[0], b[2], out=t)
    np.multiply(a[0], b[1], out=out[2])
    out[2] -= np.multiply(a[1], b[0], out=t)
    return out


def _unit_derivs_into(u, du, ddu, ws, tag, r_out):
    """_unit_derivs in aligned scratch (names prefixed ``tag``), r written to r_out."""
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


def _lin(M, diag, x):
    """M x for a constant 3×3 gain (diagonal fast path: the zeros add exactly nothing)."""
    return diag[:, None] * x if diag is not None else M @ x


def principal_angle_soa(Q):
    """Φ (N,) rad of a (3,3,N) field: atan2(‖(Q − Qᵀ)^∨‖/2, (tr Q − 1)/2).

    Accurate in absolute terms at every angle (the sine from the skew part near 0, the
    cosine near π), like so3.principal_angle.
    """
    sx = Q[2, 1] - Q[1, 2]
    sy = Q[0, 2] - Q[2, 0]
    sz = Q[1, 0] - Q[0, 1]
    return np.arctan2(0.5 * np.sqrt(sx * sx + sy * sy + sz * sz),
                      0.5 * (Q[0, 0] + Q[1, 1] + Q[2, 2] - 1.0))


def rotation_log_soa(R):
    """Rotation vectors (3, N) of a (3,3,N) field, via Shepperd's quaternion (so3.log_so3)."""
    r00, r11, r22 = R[0, 0], R[1, 1], R[2, 2]
    tr = r00 + r11 + r22
    if np.all((tr >= r00) & (tr >= r11) & (tr >= r22)):
        # every rotation below ~120° (consecutive R_d in eq. 45 always): case 0 only,
        # the same operations as the general path's first case
        d21, d02, d10 = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]
        s = 2.0 * np.sqrt(np.maximum(1.0 + tr, 0.0))
        q = np.empty((4,) + tr.shape)
        q[0] = 0.25 * s
        np.divide(d21, s, out=q[1])
        np.divide(d02, s, out=q[2])
        np.divide(d10, s, out=q[3])
        q /= np.sqrt(np.sum(q * q, axis=0))
        sv = np.sqrt(q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
        small = sv < 1e-12
        k = np.where(small, 2.0 / q[0], 2.0 * np.arctan2(sv, q[0]) / np.where(small, 1.0, sv))
        return k * q[1:]
    case = np.where((tr >= r00) & (tr >= r11) & (tr >= r22), 0,
                    np.where((r00 >= r11) & (r00 >= r22), 1, np.where(r11 >= r22, 2, 3)))
    d21, d02, d10 = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]
    s01, s02, s12 = R[0, 1] + R[1, 0], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1]
    diag = np.select([case == 0, case == 1, case == 2],
                     [1.0 + tr, 1.0 + r00 - r11 - r22, 1.0 + r11 - r00 - r22],
                     1.0 + r22 - r00 - r11)
    s = 2.0 * np.sqrt(np.maximum(diag, 0.0))
    q = np.empty((4,) + tr.shape)
    q[0] = np.select([case == 0, case == 1, case == 2], [0.25 * s, d21 / s, d02 / s], d10 / s)
    q[1] = np.select([case == 0, case == 1, case == 2], [d21 / s, 0.25 * s, s01 / s], s02 / s)
    q[2] = np.select([case == 0, case == 1, case == 2], [d02 / s, s01 / s, 0.25 * s], s12 / s)
    q[3] = np.select([case == 0, case == 1, case == 2], [d10 / s, s02 / s, s12 / s], 0.25 * s)
    q *= np.where(q[0] < 0.0, -1.0, 1.0)
    q /= np.sqrt(np.sum(q * q, axis=0))
    sv = np.sqrt(q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    small = sv < 1e-12
    k = np.where(small, 2.0 / q[0], 2.0 * np.arctan2(sv, q[0]) / np.where(small, 1.0, sv))
    return k * q[1:]


# ------------------------------------------------------------------------------ the loop
class BatchClosedLoop:
    """The closed loop of one scenario, vectorised over N vehicles.

    Parameters
    ----------
    sc : Scenario shared by every vehicle (vehicle, gains, s_d / Ω_d methods, h, reference).
    n : number of vehicles N.
    attitude : 'finite_time' (eq. 32, gains sc.attitude) or 'lee' (lee_control).
    lee_gains : LeeGains, or a pair (k_R, k_Ω) of arrays broadcastable to (3, N) — per-vehicle
        gains, used by lee_control.match_peak_torque to scan gains in one run.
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
        veh, pg, ag = sc.vehicle, sc.position, sc.attitude
        self.m, self.g, self.h = float(veh.mass), float(veh.g), float(sc.sim.h)
        self.J = np.asarray(veh.J, dtype=float)
        self._Jd = self._diag_or_none(self.J)
        self.pg = pg
        self.P = np.asarray(pg.P, dtype=float)
        self.Lv = np.asarray(pg.L_v, dtype=float)
        self._Pd = self._diag_or_none(self.P)
        self._Lvd = self._diag_or_none(self.Lv)
        self.ag = ag
        self.L = np.asarray(ag.L_Omega, dtype=float)
        self._Ld = self._diag_or_none(self.L)
        if isinstance(lee_gains, LeeGains):
            kR, kW = lee_gains.diag()
            self.kR, self.kW = kR[:, None], kW[:, None]
        else:
            self.kR = np.broadcast_to(np.asarray(lee_gains[0], float).reshape(3, -1), (3, n))
            self.kW = np.broadcast_to(np.asarray(lee_gains[1], float).reshape(3, -1), (3, n))
        self.traj = trajectory if trajectory is not None else trajectory_from_config(sc.trajectory)
        mixer = Mixer(veh.rotor)
        self.K, self.Ki = mixer.K, mixer.K_inv
        self.u_lo, self.u_hi = mixer.u_min, mixer.u_max
        self.reset()

    @staticmethod
    def _diag_or_none(M):
        return np.diag(M).copy() if np.count_nonzero(M - np.diag(np.diag(M))) == 0 else None

    def reset(self) -> None:
        """Forget the s_d branches and the finite-difference history (all vehicles)."""
        self.branch = np.zeros(self.n, dtype=np.int8)
        self.switches = np.zeros(self.n, dtype=np.int64)
        self._prev_R_d = None
        self._prev_Omega_d = None
        self._ws = _Scratch(self.n)
        # the simulated vehicles (core/plant: actuators, disturbances, LGVI), in this
        # kernel's scratch; a block kernel gets its own (_block_kernel)
        self._plant = BatchPlant.from_scenario(self.sc, self.n, ws=self._ws)

    # -- stages ----------------------------------------------------------------------
    def _position(self, R, b, v, W, ref):
        """Eq. (17)–(21) + Ω_d, Ω̇_d for every vehicle; as PositionController.update.

        With diagonal P, L_v (every shipped configuration) the fields are formed in the
        kernel's aligned scratch with ``out=`` — the same operations in the same order as
        the written-out formulas in the comments, bit for bit."""
        pg, m, g, ws = self.pg, self.m, self.g, self._ws
        mul, add, sub = np.multiply, np.add, np.subtract
        Pd, Lvd = self._Pd, self._Lvd
        if Pd is None or Lvd is None:
            return self._position_general(R, b, v, W, ref)
        Pd, Lvd = Pd[:, None], Lvd[:, None]
        T3 = ws.v('T3')
        bt = sub(b, ref.b[:, None], out=ws.v('bt'))
        vt = sub(v, ref.v[:, None], out=ws.v('vt'))
        phi = mul(Pd, bt, out=ws.v('phi'))               # φ = P b̃ + L_v ṽ + m g e3 − m a_d
        phi += mul(Lvd, vt, out=T3)
        phi[2] += m * g
        phi -= (m * ref.a)[:, None]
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
            r3 = phi / np.sqrt(_dot(phi, phi))
            dr3 = ddr3 = np.zeros_like(r3)
            self._RW = (R, W)
            s, ds, dds, c = self._select_branch(r3, dr3, ddr3, ref)
            r2 = c / np.sqrt(_dot(c, c))
            r1 = _cross(r2, r3)
            R_d = np.stack((r1, r2, r3), axis=1)
            Omega_d, dOmega_d = self._finite_difference(R_d)
            return phi, f, R_d, Omega_d, dOmega_d
        t = ws.s('t')
        a = np.divide(f, m, out=t)                       # a = −(f/m) r3b + g e3
        np.negative(a, out=a)
        a = mul(a, r3b, out=ws.v('a3'))
        a[2] += g
        am = sub(a, ref.a[:, None], out=a)               # a − a_d
        dphi = mul(Pd, vt, out=ws.v('dphi'))             # φ̇ = P ṽ + L_v (a − a_d) − m j_d
        dphi += mul(Lvd, am, out=T3)
        dphi -= (m * ref.j)[:, None]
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
        ddphi = sub(da, ref.j[:, None], out=da)          # φ̈ = P (a − a_d) + L_v (ȧ − j_d) − m s_d
        ddphi *= Lvd
        ddphi += mul(Pd, am, out=T3)
        ddphi -= (m * ref.s)[:, None]
        R_d = ws.m('R_d')
        r3, dr3, ddr3 = _unit_derivs_into(phi, dphi, ddphi, ws, 'u3', R_d[:, 2])

        self._RW = (R, W)  # the 'body' s_d reads the vehicle's own attitude
        s, ds, dds, c = self._select_branch(r3, dr3, ddr3, ref)
        s = np.broadcast_to(s, r3.shape)
        T3b = ws.v('T3b')
        dc = _cross_into(dr3, s, ws.v('dc'), t)          # ċ = ṙ3 × s + r3 × ṡ
        dc += _cross_into(r3, ds, T3b, t)
        ddc = _cross_into(ddr3, s, ws.v('ddc'), t)       # c̈ = r̈3 × s + 2 ṙ3 × ṡ + r3 × s̈
        T3b = _cross_into(dr3, ds, T3b, t)
        T3b *= 2.0
        ddc += T3b
        ddc += _cross_into(r3, dds, T3b, t)
        r2, dr2, ddr2 = _unit_derivs_into(c, dc, ddc, ws, 'u2', R_d[:, 1])
        r1 = _cross_into(r2, r3, R_d[:, 0], t)
        # Ω_d^ = R_dᵀṘ_d: Ω_d = (r3·ṙ2, r1·ṙ3, r2·ṙ1), and with rᵢ·rⱼ = δᵢⱼ
        # (so rᵢ·ṙⱼ = −ṙᵢ·rⱼ) r2·ṙ1 = −r1·ṙ2, which needs no ṙ1. Ω̇_d is the time
        # derivative of those components — equal to the skew part of R_dᵀR̈_d − Ω_d^Ω_d^
        # that position_control takes; R̈_d's first column is not needed.
        dr1 = _cross_into(dr2, r3, ws.v('dr1'), t)        # ṙ1 = ṙ2 × r3 + r2 × ṙ3
        dr1 += _cross_into(r2, dr3, T3b, t)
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

    def _position_general(self, R, b, v, W, ref):
        """_position for a non-diagonal P or L_v (numpy temporaries)."""
        pg, m, g = self.pg, self.m, self.g
        bt = b - ref.b[:, None]
        vt = v - ref.v[:, None]
        phi = _lin(self.P, self._Pd, bt) + _lin(self.Lv, self._Lvd, vt)
        phi[2] += m * g
        phi -= (m * ref.a)[:, None]
        n_phi = np.sqrt(_dot(phi, phi))
        over = n_phi > pg.f_max
        if over.any():
            phi = np.where(over, phi * (pg.f_max / np.where(over, n_phi, 1.0)), phi)
        tiny = n_phi <= 1e-9  # φ̄_c = 0 leaves r3d undefined: keep the hover direction
        if tiny.any():
            phi[:, tiny] = np.array([0.0, 0.0, 1e-9])[:, None]
        r3b = R[:, 2]
        f = np.clip(_dot(r3b, phi), pg.f_min, pg.f_max)

        if pg.omega_d_method == 'analytic':
            a = -(f / m) * r3b
            a[2] += g
            am = a - ref.a[:, None]
            dphi = _lin(self.P, self._Pd, vt) + _lin(self.Lv, self._Lvd, am) - (m * ref.j)[:, None]
            ROxe3 = R[:, 0] * W[1] - R[:, 1] * W[0]  # R (Ω × e3)
            inside = (pg.f_min < f) & (f < pg.f_max)
            df = np.where(inside, _dot(r3b, dphi) + _dot(phi, ROxe3), 0.0)
            da = -(df * r3b + f * ROxe3) / m
            ddphi = (_lin(self.P, self._Pd, am) + _lin(self.Lv, self._Lvd, da - ref.j[:, None])
                     - (m * ref.s)[:, None])
            r3, dr3, ddr3 = _unit_derivs(phi, dphi, ddphi)
        else:
            r3 = phi / np.sqrt(_dot(phi, phi))
            dr3 = ddr3 = np.zeros_like(r3)

        self._RW = (R, W)  # the 'body' s_d reads the vehicle's own attitude
        s, ds, dds, c = self._select_branch(r3, dr3, ddr3, ref)
        s = np.broadcast_to(s, r3.shape)
        if pg.omega_d_method == 'analytic':
            dc = _cross(dr3, s) + _cross(r3, ds)
            ddc = _cross(ddr3, s) + 2.0 * _cross(dr3, ds) + _cross(r3, dds)
            r2, dr2, ddr2 = _unit_derivs(c, dc, ddc)
        else:
            r2 = c / np.sqrt(_dot(c, c))
        r1 = _cross(r2, r3)
        R_d = np.stack((r1, r2, r3), axis=1)
        if pg.omega_d_method == 'analytic':
            # Ω_d^ = R_dᵀṘ_d: Ω_d = (r3·ṙ2, r1·ṙ3, r2·ṙ1), and with rᵢ·rⱼ = δᵢⱼ
            # (so rᵢ·ṙⱼ = −ṙᵢ·rⱼ) r2·ṙ1 = −r1·ṙ2, which needs no ṙ1. Ω̇_d is the time
            # derivative of those components — equal to the skew part of R_dᵀR̈_d − Ω_d^Ω_d^
            # that position_control takes; R̈_d's first column is not needed.
            dr1 = _cross(dr2, r3) + _cross(r2, dr3)
            Omega_d = np.stack((_dot(r3, dr2), _dot(r1, dr3), -_dot(r1, dr2)))
            dOmega_d = np.stack((_dot(dr3, dr2) + _dot(r3, ddr2), _dot(dr1, dr3) + _dot(r1, ddr3),
                                 -(_dot(dr1, dr2) + _dot(r1, ddr2))))
        else:
            Omega_d, dOmega_d = self._finite_difference(R_d)
        return phi, f, R_d, Omega_d, dOmega_d

    def _candidates(self, r3, ref):
        """s_d of both branches (values only) for every vehicle, (3, N) or (3, 1) each
        (position_control.transverse_vector / body_transverse_vector)."""
        pg = self.pg
        if pg.s_d_method == 'prop1':  # 𝟙 × r3d + μ e1, fallback 𝟙 × r3d + μ e2
            s0 = _ones_cross(r3)
            s1 = s0.copy()
            s0[0] += pg.mu
            s1[1] += pg.mu
            return s0, s1
        if pg.s_d_method == 'prop2':
            from .position_control import A2, A2B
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
            from .position_control import A2, A2B
            out = [A2 @ dr3, A2 @ ddr3]
            if use1.any():
                out = [np.where(use1, A2B @ x, y) for x, y in zip((dr3, ddr3), out)]
            return tuple(out)
        if pg.s_d_method == 'body':
            # ṡ = R(Ω × e), s̈ = R(Ω × (Ω × e)) = Ω_e RΩ − |Ω|² R e (Ω̇ taken as 0)
            R, W = self._RW
            ws = self._ws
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
        pg, ws = self.pg, self._ws
        s0, s1 = self._candidates(r3, ref)
        rr = np.einsum('in,in->n', r3, r3, out=ws.s('sb_rr'))

        def norm(s, tag):
            if s.shape[1] == 1:
                ss = float(np.sum(s * s))
                rs = _dot(r3, np.broadcast_to(s, r3.shape))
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
        c = _cross_into(r3, np.broadcast_to(s, r3.shape), ws.v('sb_c'), ws.s('sb_t'))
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
            Omega_d = rotation_log_soa(_matTmat(self._prev_R_d, R_d)) / self.h
            dOmega_d = zero if self._prev_Omega_d is None else \
                (Omega_d - self._prev_Omega_d) / self.h
            self._prev_Omega_d = Omega_d
        self._prev_R_d = R_d
        return Omega_d, dOmega_d

    def _finite_time(self, Q, omega, QtWd, QtdWd):
        """Eq. (32) for every vehicle (attitude_control.finite_time_torque).

        With diagonal J and L_Ω: in aligned scratch with ``out=``, the operations and
        their order those of the written-out formula (_finite_time_general), bit for bit."""
        if self._Jd is None or self._Ld is None:
            return self._finite_time_general(Q, omega, QtWd, QtdWd)
        ag, ws = self.ag, self._ws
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
        tau += _cross_into(QtWd, T, T2, t)
        _cross_into(z, QtWd, T2, t)
        T2 *= Jd
        T2 *= kappa
        tau += T2
        add(omega, QtWd, out=T)
        T *= Jd
        T2 = _cross_into(T, z, T2, t)
        T2 *= kappa
        tau += T2
        tau -= mul(ag.k_p, s, out=T)
        tau -= damp
        return tau

    def _finite_time_general(self, Q, omega, QtWd, QtdWd):
        """_finite_time for a non-diagonal J or L_Ω (numpy temporaries)."""
        ag, J = self.ag, self.J
        k1, k2, k3 = ag.K
        kappa, a, eps = ag.kappa, ag.a, ag.eps
        s = np.stack((-k2 * Q[1, 2] + k3 * Q[2, 1], k1 * Q[0, 2] - k3 * Q[2, 0],
                      -k1 * Q[0, 1] + k2 * Q[1, 0]))
        o0, o1, o2 = omega
        # x_i = ω × (row i of Q); w = Σ k_i e_i × x_i needs six components of the x_i
        x01 = o2 * Q[0, 0] - o0 * Q[0, 2]
        x02 = o0 * Q[0, 1] - o1 * Q[0, 0]
        x10 = o1 * Q[1, 2] - o2 * Q[1, 1]
        x12 = o0 * Q[1, 1] - o1 * Q[1, 0]
        x20 = o1 * Q[2, 2] - o2 * Q[2, 1]
        x21 = o2 * Q[2, 0] - o0 * Q[2, 2]
        w = np.stack((k2 * x12 - k3 * x21, -k1 * x02 + k3 * x20, k1 * x01 - k2 * x10))
        ss = _dot(s, s)
        base = ss + eps * eps
        pos = base > 0.0
        safe = np.where(pos, base, 1.0)
        inv_d = np.where(pos, safe ** (-a), 0.0)  # 1/(sᵀs + ε²)^a, 0 where s = ε = 0
        z = s * inv_d
        Hw = w - ((2.0 * a) * _dot(s, w) / safe) * s
        deriv = Hw * inv_d
        psi = omega + kappa * z
        Lpsi = _lin(self.L, self._Ld, psi)
        bp = _dot(psi, Lpsi) + eps * eps
        pp = bp > 0.0
        damp = Lpsi * np.where(pp, np.where(pp, bp, 1.0) ** (-a), 0.0)
        Jd = self._Jd
        return (_lin(J, Jd, QtdWd - kappa * deriv)
                + _cross(QtWd, _lin(J, Jd, QtWd - kappa * z))
                + kappa * _lin(J, Jd, _cross(z, QtWd))
                + kappa * _cross(_lin(J, Jd, omega + QtWd), z)
                - ag.k_p * s - damp)

    def _lee(self, Q, W, QtWd, QtdWd):
        """Lee–Leok–McClamroch torque (lee_control.lee_torque) for every vehicle."""
        J, Jd = self.J, self._Jd
        e_R = 0.5 * np.stack((Q[2, 1] - Q[1, 2], Q[0, 2] - Q[2, 0], Q[1, 0] - Q[0, 1]))
        e_W = W - QtWd
        return (-self.kR * e_R - self.kW * e_W + _cross(W, _lin(J, Jd, W))
                - _lin(J, Jd, _cross(W, QtWd) - QtdWd))

    def _mix(self, f, tau):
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

    # -- driver ----------------------------------------------------------------------
    def desired_attitude(self, b, v, t: float = 0.0, R=None, Omega=None) -> np.ndarray:
        """R_d (N, 3, 3) that eq. (17)–(21) give at time t for positions b and velocities
        v (N, 3), NED; R (N,3,3), Omega (N,3) default to hover (I, 0) and matter only for
        the 'body' s_d. Uses a fresh s_d branch (primary) and leaves this loop's state
        untouched."""
        ker = self._block_kernel(0, self.n)
        n = self.n
        R = np.repeat(np.eye(3)[None], n, 0) if R is None else np.asarray(R, float)
        W = np.zeros((n, 3)) if Omega is None else np.asarray(Omega, float)
        ref = with_heading(self.traj.sample(t), self.pg.default_yaw)
        R_d = ker._position(np.ascontiguousarray(np.transpose(R, (1, 2, 0))),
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
        phi, f, R_d, Omega_d, dOmega_d = ker._position(R, b, v, W, ref)
        ws = ker._ws
        Q = np.einsum('kin,kjn->ijn', R_d, R, out=ws.m('Q'))             # R_dᵀ R
        QtWd = np.einsum('kjn,kn->jn', Q, Omega_d, out=ws.v('QtWd'))     # Qᵀ Ω_d
        QtdWd = np.einsum('kjn,kn->jn', Q, dOmega_d, out=ws.v('QtdWd'))  # Qᵀ Ω̇_d
        if ker.attitude == 'finite_time':
            tau = ker._finite_time(Q, np.subtract(W, QtWd, out=ws.v('omega')), QtWd, QtdWd)
        else:
            tau = ker._lee(Q, W, QtWd, QtdWd)
        div = res.diverged[lo:hi]
        bad = ~np.isfinite(f + tau[0] + tau[1] + tau[2])
        if bad.any():
            div |= bad
            f = np.where(bad, 0.0, f)
            tau = np.where(bad, 0.0, tau)
        wsq, _, _, sat = ker._mix(f, tau)
        fa, taua = ker._plant.actuate(f, tau, wsq)  # the wrench the actuators produce
        Phi = principal_angle_soa(Q)
        bt = b - ref.b[:, None]
        pe = np.sqrt(_dot(bt, bt))
        if div.any():
            ok = ~div
            f, Phi, pe = np.where(ok, f, -np.inf), np.where(ok, Phi, 0.0), np.where(ok, pe, 0.0)
            tau, taua = np.where(ok, tau, 0.0), np.where(ok, taua, 0.0)
        np.maximum(res.max_f_cmd[lo:hi], f, out=res.max_f_cmd[lo:hi])
        np.maximum(res.max_tau_cmd[lo:hi], np.sqrt(_dot(tau, tau)), out=res.max_tau_cmd[lo:hi])
        np.maximum(res.max_tau_applied[lo:hi], np.sqrt(_dot(taua, taua)),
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
                   's_d_branch': ker.branch, 'saturated': sat}
            for name, arr in res.log.items():
                x = row[name]
                arr[k, lo:hi] = (np.moveaxis(x, tuple(range(x.ndim - 1)), tuple(range(1, x.ndim)))
                                 if x.ndim > 1 else x)
        if k == steps:
            return
        R, b, v, W, failed = ker._plant.integrate(R, b, v, W)
        newly = failed | ~np.isfinite(_dot(b, b) + _dot(v, v) + _dot(W, W) + R[0, 0])
        if newly.any():
            div |= newly
            # freeze a diverged vehicle at a benign hover so it cannot poison the rest
            R[:, :, newly] = np.eye(3)[:, :, None]
            b[:, newly], v[:, newly], W[:, newly] = 0.0, 0.0, 0.0
        blk[3:] = [R, b, v, W]
