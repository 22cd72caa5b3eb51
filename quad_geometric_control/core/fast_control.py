"""Fast path of the control stages: the same equations as the reference, on Python floats.

The reference stages (:mod:`.position_control`, :mod:`.attitude_control`, :mod:`.mixer`)
are written with 3-vectors and 3×3 matrices as numpy arrays, which reads like the paper
but costs ~0.5–2 µs per tiny array operation (STYLE habit 7): one control step made
~150 small arrays and took ~150–190 µs here (docs/performance.md: ~21–23 µs this way).
Here every stage is written out on scalars (floats, tuples, ``math.sqrt``), and numpy
arrays are made only for the outputs that the stage contract hands on (``AttitudeTarget``,
τ, ``MixResult``).

Contract: each class subclasses its reference class, takes the same constructor
arguments, keeps the same state (s_d branch and switch count, finite-difference history)
and returns the same types, so it drops in anywhere the reference goes. Results agree with
the reference to round-off (the reference's numpy products use fused multiply-adds, these
do not, so the last bit may differ); test/test_fast_path.py checks 1e-12 over random
inputs for every option and whole closed-loop runs. Non-finite inputs raise the
reference's ``ValueError`` naming the field.

The equations are the reference's, in the same order of operations where it matters:

* :class:`FastPositionController` — eq. (17)–(21) (φ̄_c, f, r3d, s_d by Prop. 1 eq. 22,
  Prop. 2 eq. 25, a heading or the body heading, with the hysteresis switch), Ω_d and
  Ω̇_d analytic or by the finite difference of eq. (45) (one term that is zero in exact
  arithmetic is left out of the analytic Ω̇_d, see the comment there);
* :func:`fast_finite_time_torque` / :class:`FastFiniteTimeAttitudeController` — eq. (27)
  s_K, (31) w, (30) z_K, (33) ψ, (34) H, (32) τ, with the ε regularisation;
* :class:`FastMixer` — eq. (44) inverse with the same saturation priority;
* :class:`FastControlMixin` — ``Stages.control`` (guidance sample + the three stages),
  mixed into ``closed_loop.FastStages``; with this module's three stages the step is fused
  (floats handed from stage to stage, the paper's helix sampled on floats), with outputs
  equal bit for bit to the separate calls (test/test_fast_control.py).
"""
from __future__ import annotations

import math

import numpy as np

from .attitude_control import AttitudeGains, FiniteTimeAttitudeController
from .mixer import Mixer, MixResult
from .position_control import PositionController, _raise_non_finite
from .so3 import log_so3_elements
from .trajectory import HelixTrajectory
from .types import AttitudeTarget, FlatOutput, RigidBodyState

__all__ = ['FastPositionController', 'FastFiniteTimeAttitudeController', 'FastMixer',
           'FastControlMixin', 'fast_finite_time_torque']

_array = np.array
_sqrt = math.sqrt
_HALF_PI = 0.5 * math.pi
# s_d method codes (string compares in the hot loop cost more than the arithmetic)
_PROP1, _PROP2, _HEADING, _BODY = 0, 1, 2, 3
_METHOD_CODE = {'prop1': _PROP1, 'prop2': _PROP2, 'heading': _HEADING, 'body': _BODY}


def _mat9(M) -> tuple:
    """A 3×3 matrix as nine floats, row-major."""
    return tuple(float(x) for x in np.asarray(M, dtype=float).reshape(9))


def _is_diag(M9) -> bool:
    return M9[1] == M9[2] == M9[3] == M9[5] == M9[6] == M9[7] == 0.0


def _gain_sum(P, L):
    """The function (x, y, c) ↦ (c e3 + P x) + L y on floats, for the gains of eq. (17).

    Every use of P and L_v in eq. (17) and its derivatives has this form (c = m g in
    φ̄_c, 0 in its derivatives), summed in the reference's order. Diagonal gains
    (the usual case) get a three-product version: the off-diagonal zeros add exactly 0, so
    the results are the full product's; the full version is kept for general gains.
    """
    if _is_diag(P) and _is_diag(L):
        p0, p1, p2, l0, l1, l2 = P[0], P[4], P[8], L[0], L[4], L[8]

        def pxly(x0, x1, x2, y0, y1, y2, c=0.0):
            return p0 * x0 + l0 * y0, p1 * x1 + l1 * y1, (c + p2 * x2) + l2 * y2
        return pxly

    def pxly_full(x0, x1, x2, y0, y1, y2, c=0.0):
        return ((P[0] * x0 + P[1] * x1 + P[2] * x2) + (L[0] * y0 + L[1] * y1 + L[2] * y2),
                (P[3] * x0 + P[4] * x1 + P[5] * x2) + (L[3] * y0 + L[4] * y1 + L[5] * y2),
                (c + (P[6] * x0 + P[7] * x1 + P[8] * x2))
                + (L[6] * y0 + L[7] * y1 + L[8] * y2))
    return pxly_full


_new = object.__new__


def _frozen(cls, **fields):
    """An instance of the frozen dataclass ``cls`` with ``fields`` (all of them).

    The generated ``__init__`` of a frozen dataclass sets each field through
    ``object.__setattr__`` (~1.2 µs for AttitudeTarget, a tenth of a control step here);
    filling ``__dict__`` directly gives the same object. Only for the core types, which
    have no ``__post_init__``, no slots and no validation in ``__init__``.
    """
    obj = _new(cls)
    obj.__dict__.update(fields)
    return obj


def _unit_derivs(n, u0, u1, u2, du0, du1, du2, dd0, dd1, dd2):
    """r = u/‖u‖ and ṙ, r̈ from u, u̇, ü and n = ‖u‖ (position_control.unit_vector_derivs),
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
    if code == _PROP2:   # A2 r3d (fallback A2b r3d), matrices of position_control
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
    """

    def __init__(self, mass: float, g: float, gains, h: float):
        super().__init__(mass, g, gains, h)
        # everything update() reads, in one tuple (attribute look-ups add up at this size)
        self._consts = (self.m, self.g, float(gains.f_min), float(gains.f_max),
                        float(gains.default_yaw), float(gains.mu), float(gains.s_d_switch),
                        float(gains.s_d_return), _METHOD_CODE[gains.s_d_method],
                        gains.omega_d_method == 'analytic',
                        _gain_sum(_mat9(self.P), _mat9(self.L_v)))

    def reset(self) -> None:
        super().reset()
        self._prev_R9 = None  # previous R_d as nine floats (finite difference)
        self._prev_W = None   # previous Ω_d as three floats

    def update(self, state: RigidBodyState, ref: FlatOutput) -> AttitudeTarget:
        """One step of eq. (17)–(21) plus Ω_d, Ω̇_d (as PositionController.update)."""
        try:
            return self._update(state, ref, None)[0]
        except (ZeroDivisionError, OverflowError):
            # numpy would give inf/NaN here and the reference's final check would raise;
            # Python floats raise instead — turn it into the reference's error
            _raise_non_finite(state, ref)

    def _update(self, state, ref, rf):
        """(target, floats): the target, and for the fused step
        (:meth:`FastControlMixin.control`) R row-major, Ω, R_d row-major, Ω_d, Ω̇_d as
        floats (29). ``rf``: the reference as floats, (b, v, a, j, s, yaw, yaw rate, yaw
        acceleration), 18 of them, or None to read them from ``ref``."""
        (m, g, f_min, f_max, default_yaw, mu, s_d_switch, s_d_return, code, analytic,
         pxly) = self._consts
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
            d0, d1, d2 = ref.v.tolist()
            vt0, vt1, vt2 = v0 - d0, v1 - d1, v2 - d2
            ad0, ad1, ad2 = ref.a.tolist()
            if analytic:
                j0, j1, j2 = ref.j.tolist()
                s0, s1, s2 = ref.s.tolist()
            if ref.yaw is None:
                yaw, yaw_rate, yaw_acc = default_yaw, 0.0, 0.0
            else:
                yaw, yaw_rate, yaw_acc = float(ref.yaw), float(ref.yaw_rate), float(ref.yaw_acc)
        else:
            (d0, d1, d2, e0, e1, e2, ad0, ad1, ad2, j0, j1, j2, s0, s1, s2,
             yaw, yaw_rate, yaw_acc) = rf
            bt0, bt1, bt2 = x0 - d0, x1 - d1, x2 - d2
            vt0, vt1, vt2 = v0 - e0, v1 - e1, v2 - e2

        # eq. (17): φ̄_c = m g e3 + P b̃ + L_v ṽ − m a_d
        pl0, pl1, pl2 = pxly(bt0, bt1, bt2, vt0, vt1, vt2, m * g)
        p0 = pl0 - m * ad0
        p1 = pl1 - m * ad1
        p2 = pl2 - m * ad2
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
            # φ̄̇_c and φ̄̈_c along the model a = g e3 − (f/m) R e3 (our derivation).
            fm = f / m
            a0, a1, a2 = -fm * r02, -fm * r12, g - fm * r22
            e0, e1, e2 = a0 - ad0, a1 - ad1, a2 - ad2   # a − a_d
            pl0, pl1, pl2 = pxly(vt0, vt1, vt2, e0, e1, e2)
            dp0 = pl0 - m * j0
            dp1 = pl1 - m * j1
            dp2 = pl2 - m * j2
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
            pl0, pl1, pl2 = pxly(e0, e1, e2, da0 - j0, da1 - j1, da2 - j2)
            (u0, u1, u2, du0, du1, du2, dd0, dd1, dd2) = _unit_derivs(
                n_u, p0, p1, p2, dp0, dp1, dp2, pl0 - m * s0, pl1 - m * s1, pl2 - m * s2)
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
        target = _new(AttitudeTarget)  # _frozen, written out (a third cheaper)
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


# ============================================================================ attitude
def _torque(q, o0, o1, o2, c0, c1, c2, X0, X1, X2, consts):
    """τ of eq. (32) on floats: q is Q row-major (9), ω, c = QᵀΩ_d, Ω̇_d (3 each);
    consts = (J, L_Ω row-major (9 each), K (3), κ, 1 − 1/p, ε, k_p, J and L_Ω diagonal).

    Term by term as :func:`attitude_control.finite_time_torque`; returns a 3-tuple. With
    diagonal J and L_Ω (the usual case) their products are three multiplications: the
    off-diagonal zeros add exactly 0 (as in :func:`_gain_sum`).
    """
    J, L, (k1, k2, k3), kappa, a, eps, k_p, diag = consts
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
    # (attitude_control._reg_pow, written out here and below)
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
    if diag:
        l0, l1, l2 = L[0] * y0, L[4] * y1, L[8] * y2
    else:
        l0 = L[0] * y0 + L[1] * y1 + L[2] * y2
        l1 = L[3] * y0 + L[4] * y1 + L[5] * y2
        l2 = L[6] * y0 + L[7] * y1 + L[8] * y2
    base_psi = (y0 * l0 + y1 * l1 + y2 * l2) + eps2
    d_psi = base_psi ** a if base_psi != 0.0 else 0.0
    if d_psi != 0.0:
        l0, l1, l2 = l0 / d_psi, l1 / d_psi, l2 / d_psi
    else:
        l0 = l1 = l2 = 0.0
    j00, j01, j02, j10, j11, j12, j20, j21, j22 = J
    # J(QᵀΩ̇_d − κ H w/(·))
    m0, m1, m2 = e0 - kappa * h0, e1 - kappa * h1, e2 - kappa * h2
    if diag:
        t0, t1, t2 = j00 * m0, j11 * m1, j22 * m2
    else:
        t0 = j00 * m0 + j01 * m1 + j02 * m2
        t1 = j10 * m0 + j11 * m1 + j12 * m2
        t2 = j20 * m0 + j21 * m1 + j22 * m2
    # (QᵀΩ_d)× J(QᵀΩ_d − κ z_K)
    m0, m1, m2 = c0 - kappa * z0, c1 - kappa * z1, c2 - kappa * z2
    if diag:
        n0, n1, n2 = j00 * m0, j11 * m1, j22 * m2
    else:
        n0 = j00 * m0 + j01 * m1 + j02 * m2
        n1 = j10 * m0 + j11 * m1 + j12 * m2
        n2 = j20 * m0 + j21 * m1 + j22 * m2
    t0 += c1 * n2 - c2 * n1
    t1 += c2 * n0 - c0 * n2
    t2 += c0 * n1 - c1 * n0
    # κ J(z_K × QᵀΩ_d)
    m0, m1, m2 = z1 * c2 - z2 * c1, z2 * c0 - z0 * c2, z0 * c1 - z1 * c0
    if diag:
        t0 += kappa * (j00 * m0)
        t1 += kappa * (j11 * m1)
        t2 += kappa * (j22 * m2)
    else:
        t0 += kappa * (j00 * m0 + j01 * m1 + j02 * m2)
        t1 += kappa * (j10 * m0 + j11 * m1 + j12 * m2)
        t2 += kappa * (j20 * m0 + j21 * m1 + j22 * m2)
    # κ (J(ω + QᵀΩ_d)) × z_K
    m0, m1, m2 = o0 + c0, o1 + c1, o2 + c2
    if diag:
        n0, n1, n2 = j00 * m0, j11 * m1, j22 * m2
    else:
        n0 = j00 * m0 + j01 * m1 + j02 * m2
        n1 = j10 * m0 + j11 * m1 + j12 * m2
        n2 = j20 * m0 + j21 * m1 + j22 * m2
    t0 += kappa * (n1 * z2 - n2 * z1)
    t1 += kappa * (n2 * z0 - n0 * z2)
    t2 += kappa * (n0 * z1 - n1 * z0)
    # − k_p s_K − damping
    return t0 - k_p * s0 - l0, t1 - k_p * s1 - l1, t2 - k_p * s2 - l2


def _attitude_errors9(R, Omega, R_d, Omega_d):
    """Q = R_dᵀR (9 floats, row-major), ω = Ω − QᵀΩ_d and c = QᵀΩ_d (3 floats each).

    Scalar products, not numpy's: inside the control step each small numpy product costs
    ~1.5 µs (measured: ~3.4 µs for these two). Q and ω then differ from the reference's
    in the last bit, which matters only where the law itself is ill-conditioned — at
    s_K, ψ within round-off of 0 with p near 2, where z_K ~ s/|s|^{2(1−1/p)} takes the
    direction of the rounding error (see test/test_fast_path.py).
    """
    W0, W1, W2 = Omega_d.tolist()
    w0, w1, w2 = Omega.tolist()
    return _attitude_errors_f(R.ravel().tolist(), w0, w1, w2, R_d.ravel().tolist(), W0, W1, W2)


def _attitude_errors_f(b, w0, w1, w2, a, W0, W1, W2):
    """:func:`_attitude_errors9` of R = b, R_d = a (9 floats each, row-major), Ω, Ω_d."""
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


def fast_finite_time_torque(Q, omega, Omega_d, dOmega_d, J, gains: AttitudeGains) -> np.ndarray:
    """Finite-time attitude torque τ, eq. (32), on floats; the contract of
    :func:`attitude_control.finite_time_torque` (arrays in, (3,) N·m FRD out)."""
    Q = np.asarray(Q, dtype=float)
    o0, o1, o2 = (float(x) for x in omega)
    c0, c1, c2 = (Q.T @ np.asarray(Omega_d, dtype=float)).tolist()  # as the reference
    X0, X1, X2 = (float(x) for x in dOmega_d)
    return _array(_torque(_mat9(Q), o0, o1, o2, c0, c1, c2, X0, X1, X2,
                          _torque_consts(J, gains)))


def _torque_consts(J, gains: AttitudeGains) -> tuple:
    J9, L9 = _mat9(J), _mat9(gains.L_Omega)
    return (J9, L9, tuple(float(k) for k in gains.K), float(gains.kappa), float(gains.a),
            float(gains.eps), float(gains.k_p), _is_diag(J9) and _is_diag(L9))


class FastFiniteTimeAttitudeController(FiniteTimeAttitudeController):
    """:class:`FiniteTimeAttitudeController` (eq. 32) on floats; ``update(state, target)
    -> tau`` (3,), N·m, FRD. Parameters as the reference: J (3,3) kg·m², AttitudeGains
    (read once, at construction)."""

    def __init__(self, J, gains: AttitudeGains):
        super().__init__(J, gains)
        self._consts = _torque_consts(self.J, gains)

    def update(self, state: RigidBodyState, target: AttitudeTarget) -> np.ndarray:
        try:
            q, o0, o1, o2, c0, c1, c2 = _attitude_errors9(state.R, state.Omega, target.R_d,
                                                          target.Omega_d)
            X0, X1, X2 = target.dOmega_d.tolist()
            t0, t1, t2 = _torque(q, o0, o1, o2, c0, c1, c2, X0, X1, X2, self._consts)
        except (ZeroDivisionError, OverflowError):
            t0 = t1 = t2 = math.nan  # numpy would have given a non-finite τ: name the input
        if not math.isfinite(t0 + t1 + t2):
            # the reference's checks and messages (one implementation of the naming)
            return super().update(state, target)
        return _array((t0, t1, t2))


# =============================================================================== mixer
class FastMixer(Mixer):
    """:class:`Mixer` (eq. 44 inverse, saturation by priority) on floats;
    ``mix(f, tau) -> MixResult``, the same priorities: roll/pitch, thrust, yaw last."""

    def __init__(self, rotor):
        super().__init__(rotor)
        self._Ki = tuple(tuple(r) for r in self.K_inv.tolist())
        self._K16 = tuple(self.K.reshape(16).tolist())

    def mix(self, f: float, tau) -> MixResult:
        """Rotor speeds for the wrench [f, τ] (eq. 44), saturated by priority."""
        t0, t1, t2 = tau.tolist() if type(tau) is np.ndarray else (float(x) for x in tau)
        f = float(f)
        if not math.isfinite(f + t0 + t1 + t2):
            return super().mix(f, tau)  # raises the reference's ValueError naming f or tau
        return self._mix(f, t0, t1, t2)

    def _mix(self, f, t0, t1, t2):
        """:meth:`mix` of finite floats f, τ."""
        (a0, a1, a2, a3), (b0, b1, b2, b3), (c0, c1, c2, c3), (d0, d1, d2, d3) = self._Ki
        lo, hi = self.u_min, self.u_max
        # K⁻¹u, rotor by rotor (rows of K⁻¹)
        u0 = a0 * f + a1 * t0 + a2 * t1 + a3 * t2
        u1 = b0 * f + b1 * t0 + b2 * t1 + b3 * t2
        u2 = c0 * f + c1 * t0 + c2 * t1 + c3 * t2
        u3 = d0 * f + d1 * t0 + d2 * t1 + d3 * t2
        if (lo <= u0 <= hi and lo <= u1 <= hi and lo <= u2 <= hi and lo <= u3 <= hi):
            w0, w1, w2, w3 = u0, u1, u2, u3
            sat = False
        else:
            sat = True
            # per-rotor contributions of each channel (columns of K⁻¹)
            rp0, rp1 = a1 * t0 + a2 * t1, b1 * t0 + b2 * t1
            rp2, rp3 = c1 * t0 + c2 * t1, d1 * t0 + d2 * t1
            cy0, cy1, cy2, cy3 = a3 * t2, b3 * t2, c3 * t2, d3 * t2
            # 1. roll/pitch must fit in the band by themselves
            rp_max, rp_min = max(rp0, rp1, rp2, rp3), min(rp0, rp1, rp2, rp3)
            span = rp_max - rp_min
            if span > hi - lo:
                k = (hi - lo) / span
                rp0, rp1, rp2, rp3 = rp0 * k, rp1 * k, rp2 * k, rp3 * k
                rp_max, rp_min = max(rp0, rp1, rp2, rp3), min(rp0, rp1, rp2, rp3)
            # 2. collective: the common mode closest to the request (K⁻¹[:,0] is uniform)
            base = min(max(a0 * f, lo - rp_min), hi - rp_max)
            w0, w1, w2, w3 = base + rp0, base + rp1, base + rp2, base + rp3
            # 3. yaw: the largest fraction α ∈ [0, 1] that keeps every rotor in band
            #    (written out rotor by rotor: a loop over tuples costs more than the math)
            alpha = 1.0
            if cy0 > 0.0:
                alpha = min(alpha, (hi - w0) / cy0)
            elif cy0 < 0.0:
                alpha = min(alpha, (lo - w0) / cy0)
            if cy1 > 0.0:
                alpha = min(alpha, (hi - w1) / cy1)
            elif cy1 < 0.0:
                alpha = min(alpha, (lo - w1) / cy1)
            if cy2 > 0.0:
                alpha = min(alpha, (hi - w2) / cy2)
            elif cy2 < 0.0:
                alpha = min(alpha, (lo - w2) / cy2)
            if cy3 > 0.0:
                alpha = min(alpha, (hi - w3) / cy3)
            elif cy3 < 0.0:
                alpha = min(alpha, (lo - w3) / cy3)
            if alpha < 0.0:
                alpha = 0.0
            # the clip (np.clip: min(max(x, lo), hi)) only removes round-off
            w0, w1, w2, w3 = w0 + alpha * cy0, w1 + alpha * cy1, w2 + alpha * cy2, w3 + alpha * cy3
            w0 = hi if w0 > hi else (lo if w0 < lo else w0)
            w1 = hi if w1 > hi else (lo if w1 < lo else w1)
            w2 = hi if w2 > hi else (lo if w2 < lo else w2)
            w3 = hi if w3 > hi else (lo if w3 < lo else w3)
        K = self._K16
        u = _array((u0, u1, u2, u3))
        res = _new(MixResult)  # _frozen, written out
        d = res.__dict__
        d['omega'] = _array((_sqrt(w0), _sqrt(w1), _sqrt(w2), _sqrt(w3)))
        d['omega_sq'] = u if not sat else _array((w0, w1, w2, w3))
        d['f'] = K[0] * w0 + K[1] * w1 + K[2] * w2 + K[3] * w3
        d['tau'] = _array((K[4] * w0 + K[5] * w1 + K[6] * w2 + K[7] * w3,
                           K[8] * w0 + K[9] * w1 + K[10] * w2 + K[11] * w3,
                           K[12] * w0 + K[13] * w1 + K[14] * w2 + K[15] * w3))
        d['saturated'] = sat
        d['omega_sq_unsat'] = u
        return res


# ============================================================================== stages
def _helix_sample(traj: HelixTrajectory, t: float, default_yaw: float):
    """``with_heading(traj.sample(t), default_yaw)`` for t in [t_start, t_end], and the
    same reference as 18 floats (b, v, a, j, s, yaw, yaw rate, yaw acceleration; the
    ``rf`` of :meth:`FastPositionController._update`).

    The helix of §6.2 (trajectory.HelixTrajectory._sample_inside), expression by
    expression, so the arrays are bit-identical; what it saves is the generated
    ``FlatOutput.__init__``, the second FlatOutput that fills in the heading and reading
    the arrays back into floats (~2 µs of a ~25 µs step).
    """
    tau = t - traj.t_start
    w = traj.omega
    sn, cs = math.sin(w * tau), math.cos(w * tau)
    rx, ry = traj.radius_x, traj.radius_y
    c0, c1, c2 = traj.center.tolist()
    w2 = w * w
    w3 = w2 * w
    w4 = w2 * w2
    climb = traj.climb_rate
    yaw = traj._yaw_const
    yaw = float(default_yaw) if yaw is None else yaw
    rf = (c0 + rx * sn, c1 + ry * cs, c2 + climb * tau,
          rx * w * cs, -ry * w * sn, climb,
          -rx * w2 * sn, -ry * w2 * cs, 0.0,
          -rx * w3 * cs, ry * w3 * sn, 0.0,
          rx * w4 * sn, ry * w4 * cs, 0.0,
          yaw, 0.0, 0.0)
    ref = _new(FlatOutput)
    d = ref.__dict__
    d['t'] = t
    d['b'] = _array(rf[0:3])
    d['v'] = _array(rf[3:6])
    d['a'] = _array(rf[6:9])
    d['j'] = _array(rf[9:12])
    d['s'] = _array(rf[12:15])
    d['yaw'] = yaw
    d['yaw_rate'] = 0.0
    d['yaw_acc'] = 0.0
    return ref, rf


class FastControlMixin:
    """``Stages.control`` without its avoidable costs, mixed into ``Stages`` as
    ``closed_loop.FastStages`` (defined there: closed_loop imports this module).

    The heading is filled in by building the FlatOutput directly (``dataclasses.replace``
    costs ~8 µs), and f is taken from the target, where the position stage computed it by
    eq. (18) from the same φ̄_c and R (``Stages.control`` evaluates it a second time).
    When the stages are this module's own (position, eq. 32, mixer), the step is fused:
    the stages hand each other floats instead of converting their output arrays back
    (R, Ω, R_d, Ω_d, Ω̇_d, τ), and the paper's helix is sampled on floats
    (:func:`_helix_sample`); the outputs are the same objects with the same values.
    """

    def control(self, state: RigidBodyState):
        """Guidance + position + attitude + mixer at ``state.t``. Returns
        (ref, target, f, tau, mix), as ``Stages.control``."""
        pos, att, mixer, traj = self.position, self.attitude, self.mixer, self.trajectory
        if (type(pos) is FastPositionController and type(att) is FastFiniteTimeAttitudeController
                and type(mixer) is FastMixer):
            return self._fused_control(state, pos, att, mixer, traj)
        ref = traj.sample(state.t)
        if ref.yaw is None:  # closed_loop.with_heading
            ref = _frozen(FlatOutput, t=ref.t, b=ref.b, v=ref.v, a=ref.a, j=ref.j, s=ref.s,
                          yaw=float(self.default_yaw), yaw_rate=0.0, yaw_acc=0.0)
        target = pos.update(state, ref)
        f = target.f
        tau = att.update(state, target)
        return ref, target, f, tau, mixer.mix(f, tau)

    def _fused_control(self, state, pos, att, mixer, traj):
        """:meth:`control` for this module's three stages (same calls, floats between)."""
        t = state.t
        if type(traj) is HelixTrajectory and traj.t_start <= t <= traj.t_end:
            ref, rf = _helix_sample(traj, float(t), self.default_yaw)
        else:  # outside [t_start, t_end] (held boundary), non-finite t, other trajectories
            ref, rf = traj.sample(t), None
            if ref.yaw is None:  # closed_loop.with_heading
                ref = _frozen(FlatOutput, t=ref.t, b=ref.b, v=ref.v, a=ref.a, j=ref.j,
                              s=ref.s, yaw=float(self.default_yaw), yaw_rate=0.0,
                              yaw_acc=0.0)
        try:
            target, (R9, o0, o1, o2, Rd9, W0, W1, W2, X0, X1, X2) = pos._update(state, ref, rf)
        except (ZeroDivisionError, OverflowError):
            _raise_non_finite(state, ref)  # as FastPositionController.update
        f = target.f
        try:
            q, o0, o1, o2, c0, c1, c2 = _attitude_errors_f(R9, o0, o1, o2, Rd9, W0, W1, W2)
            t0, t1, t2 = _torque(q, o0, o1, o2, c0, c1, c2, X0, X1, X2, att._consts)
        except (ZeroDivisionError, OverflowError):
            t0 = t1 = t2 = math.nan
        if not math.isfinite(t0 + t1 + t2):
            tau = att.update(state, target)  # raises the reference's error, as update()
            return ref, target, f, tau, mixer.mix(f, tau)
        return ref, target, f, _array((t0, t1, t2)), mixer._mix(f, t0, t1, t2)
