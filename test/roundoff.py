"""First-order round-off bounds for comparing two floating-point forms of one law.

Why: a fast scalar form and a batch kernel compute the reference form's formula in another
order (Python floats vs numpy; numpy's SIMD loops sum, fuse (FMA) and evaluate ``pow`` /
``sin`` differently on different CPUs), so their results differ from the reference's in
the last bits — by an amount that depends on the conditioning at the point, not on the
machine. A fixed tolerance read off one machine fails on another (issue 14); these bounds
are derived instead.

Model (Higham, *Accuracy and Stability of Numerical Algorithms*, §2–3): every elementary
operation returns the exact result times (1 + δ), |δ| ≤ u = 2⁻⁵³ — whatever the order,
with or without FMA (one rounding for a·b + c is within the same bound) — except
transcendental functions (``**``/``np.power``, sin, cos, atan2, log), which numpy's SIMD
paths (SVML on AVX-512) evaluate to within 4 ulp and libm to within 1. Inputs are
identical for the two forms (no input error), unless stated.

A :class:`B` is a pair (m, e): an upper bound m on the norm of a quantity and a bound e on
the norm of its computed error in one form. The operations below propagate them to first
order; a sum of n terms, in any order, errs by at most (n − 1) u Σ m_i (plus the terms'
own errors). Divisors enter with their *actual* magnitude (from the reference), since a
division amplifies by 1/|divisor|. Two forms, each within e of the exact value, differ by
at most 2e; the tests allow :data:`SAFETY` × 2e, the extra factor covering the neglected
second-order terms (e² ≪ e for the cases compared) and loose operation counts.
"""
from __future__ import annotations

import math

import numpy as np

from quad_geometric_control.core.laws.position import (
    _cross_norm_derivs, body_transverse_vector, control_force, desired_attitude,
    thrust_magnitude, transverse_vector, unit_vector_derivs)
from quad_geometric_control.core.laws.attitude import attitude_errors
from quad_geometric_control.core.laws.lee import LeeAttitudeController
from quad_geometric_control.core.plant.vehicle import Plant
from quad_geometric_control.core.so3 import cross, principal_angle
from quad_geometric_control.core.types import (
    AttitudeTarget, RigidBodyState, resolve_heading, with_heading)

U = 2.0 ** -53          # unit round-off of IEEE double
ULP_FN = 4.0            # transcendental functions: ≤ 4 ulp (SVML on AVX-512), ≤ 1 (libm)
SAFETY = 4.0            # × 2 forms: see the module docstring


def _norm(x) -> float:
    """Euclidean norm (of a vector; Frobenius of a matrix)."""
    x = np.asarray(x, dtype=float).ravel()
    return math.sqrt(float(x @ x))


class B:
    """(m, e): magnitude bound and first-order error bound of one computed quantity."""

    __slots__ = ('m', 'e')

    def __init__(self, m: float, e: float = 0.0):
        self.m, self.e = float(m), float(e)

    def __repr__(self):
        return f'B(m={self.m:.3g}, e={self.e:.3g})'


def exact(m) -> B:
    return B(m, 0.0)


def add(*terms: B, m: float | None = None, n: int | None = None) -> B:
    """Σ terms (signs do not matter for the bound): n − 1 roundings (n = number of terms,
    or more where the formula carries zero products); ``m`` the result's actual size."""
    k = (len(terms) if n is None else n) - 1
    mm = sum(t.m for t in terms)
    return B(mm if m is None else m, sum(t.e for t in terms) + k * U * mm)


def mul(a: B, b: B, n: int = 1) -> B:
    """a·b for scalars, a matrix-vector, dot or cross product (n roundings per component:
    3 for a dot of 3-vectors, 2 for a cross product, 1 for scalar × vector)."""
    return B(a.m * b.m, a.m * b.e + a.e * b.m + n * U * a.m * b.m)


def scale(c: float, a: B) -> B:
    """c·a for an exact constant c."""
    c = abs(float(c))
    return B(c * a.m, c * a.e + U * c * a.m)


def div(a: B, b_actual: float, e_b: float = 0.0) -> B:
    """a / b with |b| = b_actual > 0 (the actual value) and error e_b."""
    q = a.m / b_actual
    return B(q, (a.e + q * e_b) / b_actual + U * q)


def norm_of(a: B, actual: float) -> B:
    """‖a‖ computed as √(a·a): error ≤ e(a) + 2u‖a‖ (3-term dot and a correctly rounded
    sqrt); ``actual`` its value (a divisor)."""
    return B(actual, a.e + 2.0 * U * actual)


def power(a_actual: float, e_a: float, p: float) -> B:
    """x^p for x = a_actual > 0 with error e_a: |p| x^{p−1} e_a + ULP_FN u x^p."""
    y = a_actual ** p
    return B(y, abs(p) * a_actual ** (p - 1.0) * e_a + ULP_FN * U * y)


def unit_derivs(n_actual: float, u: B, du: B, ddu: B, actual=None):
    """r = u/‖u‖, ṙ, r̈ (position.unit_vector_derivs): bounds for (r, ṙ, r̈). ``actual``:
    the exact (r, ṙ, r̈) when known (their sizes replace the triangle-inequality bounds)."""
    size = (lambda k, m: m) if actual is None else (
        lambda k, m: float(np.linalg.norm(actual[k])))
    n = norm_of(u, n_actual)
    r = div(u, n_actual, n.e)
    r = B(1.0, r.e)
    dn = mul(r, du, 3)
    N1 = add(du, mul(r, dn))                          # u̇ − r (r·u̇)
    dr = div(N1, n_actual, n.e)
    dr = B(size(1, dr.m), dr.e)
    ddn = add(mul(dr, du, 3), mul(r, ddu, 3))
    N2 = add(ddu, scale(2.0, mul(dn, dr)), mul(r, ddn))  # ü − 2 ṅ ṙ − r n̈
    ddr = div(N2, n_actual, n.e)
    ddr = B(size(2, ddr.m), ddr.e)
    return r, dr, ddr


def tol(b: B) -> float:
    """Allowed difference between two forms each within b.e of the exact value."""
    return SAFETY * 2.0 * b.e


# ----------------------------------------------------------------- position law, eq. 17–21
def position_law_bounds(m: float, g: float, gains, state, ref, branch: int) -> dict:
    """Bounds (:class:`B`) on φ̄_c, f, R_d (max entry), and for 'analytic' Ω_d and Ω̇_d, of
    one step of the position law at ``state``, ``ref`` with s_d branch ``branch`` (the one
    the reference took). Also 'phi_norm' and 'c_norm', the divisors ‖φ̄_c‖ and
    ‖r3d × s_d‖, and 'f_unclamped', (R e3)·φ̄_c before the thrust clamps. The sizes
    of the intermediate vectors are the exact ones, evaluated with
    the reference's own functions (φ̄̇_c and φ̄̈_c are eq. 17's form with g = 0, as the law
    differentiates it); the errors are propagated through the law's steps in order."""
    nrm = _norm
    Pm = np.asarray(gains.P, float)
    Lm = np.asarray(gains.L_v, float)
    P, L = float(np.max(np.abs(Pm))), float(np.max(np.abs(Lm)))
    yaw, yr, ya = resolve_heading(ref.yaw, ref.yaw_rate, ref.yaw_acc, gains.default_yaw)
    # -- exact values (reference functions)
    D = float(gains.drag)        # the drag feed-forward (0: eq. 17 as printed)
    bt_v, vt_v = state.b - ref.b, state.v - ref.v
    phi_v = control_force(m, g, Pm, Lm, bt_v, vt_v, ref.a, D, ref.v)
    n_raw = nrm(phi_v)
    n_phi = min(n_raw, gains.f_max)
    phi_v = phi_v * (n_phi / n_raw)
    r3b = state.R[:, 2]
    f_v = thrust_magnitude(phi_v, state.R, gains.f_min, gains.f_max)
    ROxe3_v = state.R @ cross(state.Omega, np.array([0.0, 0.0, 1.0]))
    a_v = g * np.array([0.0, 0.0, 1.0]) - (f_v / m) * r3b - (D / m) * state.v
    dphi_v = control_force(m, 0.0, Pm, Lm, vt_v, a_v - ref.a, ref.j, D, ref.a)
    inside = gains.f_min < f_v < gains.f_max
    df_v = float(r3b @ dphi_v + phi_v @ ROxe3_v) if inside else 0.0
    da_v = -(df_v * r3b + f_v * ROxe3_v) / m - (D / m) * a_v
    ddphi_v = control_force(m, 0.0, Pm, Lm, a_v - ref.a, da_v - ref.j, ref.s, D, ref.j)
    r3d = unit_vector_derivs(phi_v, dphi_v, ddphi_v)
    if gains.s_d_method == 'body':
        s_v = body_transverse_vector(branch, state.R, state.Omega)
    else:
        s_v = transverse_vector(gains.s_d_method, branch, *r3d, gains.mu, yaw, yr, ya)
    R_d, dR_d, ddR_d = desired_attitude(*r3d, *s_v)
    c_norm = nrm(cross(r3d[0], s_v[0]))
    c_v = _cross_norm_derivs(*r3d, *s_v)[:3]
    out = {'phi_norm': n_phi, 'c_norm': c_norm, 'f_unclamped': float(r3b @ phi_v)}
    # -- errors, step by step (module docstring)
    W = nrm(state.Omega)
    bt = B(nrm(bt_v), U * (nrm(state.b) + nrm(ref.b)))
    vt = B(nrm(vt_v), U * (nrm(state.v) + nrm(ref.v)))
    # φ̄_c = m g e3 + P b̃ + L_v ṽ − m a_d − D v_d (the reference's full products: 5 terms
    # a row, one more with drag; each product D x rounds once: scale)
    phi = add(exact(m * g), mul(exact(P), bt), mul(exact(L), vt), exact(m * nrm(ref.a)),
              scale(D, exact(nrm(ref.v))), m=n_raw, n=9)
    if n_raw > gains.f_max:  # scaled back to f_max along itself
        k = gains.f_max / n_raw
        phi = B(n_phi, k * phi.e + n_phi * (norm_of(phi, n_raw).e / n_raw + 2.0 * U))
    f = B(f_v, phi.e + 3.0 * U * n_phi)               # (R e3)·φ̄_c, ‖R e3‖ = 1
    out.update(phi_c=phi, f=f)
    trig = ULP_FN * U * (1.0 + abs(yaw) + math.pi)   # cos, sin of ψ (+ π/2, rounded)
    analytic = gains.omega_d_method == 'analytic'
    if analytic:
        # g e3 − (f/m) R e3 − (D/m) v
        a = B(nrm(a_v), f.e / m + 3.0 * U * (g + f_v / m + 2.0 * D / m * nrm(state.v)))
        am = add(a, exact(nrm(ref.a)), m=nrm(a_v - ref.a))
        dphi = add(mul(exact(P), vt), mul(exact(L), am), exact(m * nrm(ref.j)),
                   scale(D, exact(nrm(ref.a))), m=nrm(dphi_v), n=9)
        ROxe3 = B(nrm(ROxe3_v), 3.0 * U * W)
        df = add(mul(exact(1.0), dphi, 3), mul(phi, ROxe3, 3), m=abs(df_v))
        da = scale(1.0 / m, add(mul(df, exact(1.0)), mul(f, ROxe3),
                                m=m * nrm(da_v) + D * a.m))
        if D:                                          # − (D/m) a
            da = add(da, scale(D / m, a), m=nrm(da_v))
        ddphi = add(mul(exact(P), am), mul(exact(L), add(da, exact(nrm(ref.j)))),
                    exact(m * nrm(ref.s)), scale(D, exact(nrm(ref.j))), m=nrm(ddphi_v), n=9)
        r3, dr3, ddr3 = unit_derivs(n_phi, phi, dphi, ddphi, r3d)
    else:
        r3 = B(1.0, div(phi, n_phi, norm_of(phi, n_phi).e).e)
        dr3 = ddr3 = exact(0.0)
    # s_d of the branch and its derivatives
    sz = [nrm(x) for x in s_v]
    if gains.s_d_method == 'body':   # R e exact; R(Ω × e), R(Ω × (Ω × e))
        s, ds, dds = exact(1.0), B(sz[1], 6.0 * U * W), B(sz[2], 12.0 * U * W * W)
    elif gains.s_d_method == 'heading':
        s = B(1.0, trig)
        ds = B(sz[1], trig * abs(yr) + U * abs(yr))
        dds = B(sz[2], (trig + 3.0 * U) * (abs(ya) + yr * yr))
    else:  # prop1: 𝟙 × r3d + μ e; prop2: A r3d (‖𝟙 ×‖, ‖A‖ ≤ 2; 2 roundings a row)
        mu = gains.mu if gains.s_d_method == 'prop1' else 0.0
        s, ds, dds = (B(z, 2.0 * x.e + 3.0 * U * (2.0 * x.m + c))
                      for z, x, c in zip(sz, (r3, dr3, ddr3), (mu, 0.0, 0.0)))
    c = B(c_norm, mul(r3, s, 2).e)                    # r3d × s_d
    if not analytic:
        r2 = B(1.0, div(c, c_norm, norm_of(c, c_norm).e).e)
        r1 = mul(r2, r3, 2)
        out['R_d'] = B(1.0, max(r1.e, r2.e, r3.e))
        return out
    dc = add(mul(dr3, s, 2), mul(r3, ds, 2), m=nrm(cross(r3d[1], s_v[0])
                                                   + cross(r3d[0], s_v[1])))
    ddc = add(mul(ddr3, s, 2), scale(2.0, mul(dr3, ds, 2)), mul(r3, dds, 2))
    r2, dr2, ddr2 = unit_derivs(c_norm, c, dc, ddc, c_v)
    r1 = B(1.0, mul(r2, r3, 2).e)
    dr1 = add(mul(dr2, r3, 2), mul(r2, dr3, 2), m=nrm(dR_d[:, 0]))
    ddr1 = add(mul(ddr2, r3, 2), scale(2.0, mul(dr2, dr3, 2)), mul(r2, ddr3, 2),
               m=nrm(ddR_d[:, 0]))
    out['R_d'] = B(1.0, max(r1.e, r2.e, r3.e))
    # Ω_d: components r_i·ṙ_j (the reference takes the skew part of R_dᵀṘ_d: two of them)
    cols = ((r1, dr1, ddr1), (r2, dr2, ddr2), (r3, dr3, ddr3))
    out['Omega_d'] = add(*(mul(ci[0], cj[1], 3) for ci in cols for cj in cols))
    # Ω̇_d: ṙ_i·ṙ_j + r_i·r̈_j (skew part of R_dᵀR̈_d − Ω_d^Ω_d^)
    out['dOmega_d'] = add(*(add(mul(ci[1], cj[1], 3), mul(ci[0], cj[2], 3))
                            for ci in cols for cj in cols))
    return out


def finite_difference_bounds(e_Rd: float, e_Rd_prev: float, theta: float, h: float,
                             e_W_prev: float | None) -> tuple:
    """Bounds on Ω_d = log(R_d,k−1ᵀ R_d,k)^∨/h and Ω̇_d = (Ω_d,k − Ω_d,k−1)/h (eq. 45) from
    the R_d errors of the two samples; θ the angle between them. The log's condition
    number is ~1 for small θ and grows like θ/sin θ towards π (the axis becomes
    undetermined). Returns (e(Ω_d), e(Ω̇_d) or None without a previous Ω_d)."""
    kappa = 1.0 if theta < 1e-8 else theta / max(math.sin(theta), 1e-300)
    e_M = 3.0 * (e_Rd + e_Rd_prev) + 3.0 * U                  # R_d,k−1ᵀ R_d,k entries
    e_W = (4.0 * kappa * (e_M + ULP_FN * U * (1.0 + theta))) / h + U * theta / h
    e_dW = None if e_W_prev is None else (e_W + e_W_prev) / h + U * 2.0 * math.pi / h ** 2
    return e_W, e_dW


# ------------------------------------------------------------ finite-time law, eq. 27–32
def torque_bound(Q, omega, QtWd, QtdWd, J, gains, e_Q: float = 0.0, e_omega: float = 0.0,
                 e_c: float = 0.0, e_X: float | None = None) -> B:
    """Bound on τ of eq. (32) at (Q, ω, c = QᵀΩ_d, QᵀΩ̇_d) (exact values). ``e_Q`` (per
    entry), ``e_omega``, ``e_c``: errors of inputs that the forms compute differently
    (e.g. Q = R_dᵀR and ω from a state: 3-term dots); ``e_X`` that of QᵀΩ̇_d (default: each
    form computes it as a 3-term dot of the same Q, Ω̇_d).

    The law's conditioning enters through the divisors (sᵀs + ε²)^{1−1/p} (z_K and the
    derivative term grow like |s|^{−2(1−1/p)} as s_K → 0 with ε = 0) and
    (ψᵀL_Ωψ + ε²)^{1−1/p} (damping). Where s_K or ψ is within its own error of 0 (ε = 0)
    the law is discontinuous to round-off (the 0/0 branches): the bound is infinite."""
    nrm = _norm
    K = np.asarray(gains.K, float)
    a, eps, kappa = gains.a, gains.eps, gains.kappa
    Jm = float(np.max(np.abs(np.asarray(J))))
    Lm = float(np.max(np.abs(np.asarray(gains.L_Omega))))
    Kmax = float(np.max(K))
    inf = B(math.inf, math.inf)
    om = B(nrm(omega), e_omega)
    s_val = np.array([-K[1] * Q[1, 2] + K[2] * Q[2, 1], K[0] * Q[0, 2] - K[2] * Q[2, 0],
                      -K[0] * Q[0, 1] + K[1] * Q[1, 0]])
    ns = float(nrm(s_val))
    s = B(ns, 2.0 * Kmax * (2.0 * e_Q + 2.0 * U))           # s_K: two k·Q terms a row
    w = B(2.0 * Kmax * om.m, 2.0 * Kmax * (2.0 * (om.e + e_Q * om.m) + 4.0 * U * om.m))
    base = ns * ns + eps * eps
    if base > 0.0:
        e_base = 2.0 * ns * s.e + 3.0 * U * base
        if e_base >= 0.5 * base:
            return inf
        d = power(base, e_base, a)
        z = div(s, d.m, d.e)
        k = div(scale(2.0 * a, mul(s, w, 3)), base, e_base)
        deriv = div(add(w, mul(k, s)), d.m, d.e)
    elif s.e > 0.0:
        return inf
    else:
        z = deriv = exact(0.0)
    psi_val = np.asarray(omega) + kappa * (s_val / base ** a if base > 0.0 else 0.0)
    psi = add(om, scale(kappa, z), m=float(nrm(psi_val)))
    Lpsi = mul(exact(Lm), psi, 3)
    bp = float(psi_val @ np.asarray(gains.L_Omega) @ psi_val) + eps * eps
    if bp > 0.0:
        e_bp = 2.0 * Lm * psi.m * psi.e + 3.0 * U * Lm * psi.m ** 2
        if e_bp >= 0.5 * bp:
            return inf
        dpsi = power(bp, e_bp, a)
        damp = div(Lpsi, dpsi.m, dpsi.e)
    elif psi.e > 0.0:
        return inf
    else:
        damp = exact(0.0)
    c = B(nrm(QtWd), e_c)
    X = B(nrm(QtdWd), 3.0 * (U + e_Q) * nrm(QtdWd) if e_X is None else e_X)
    Jx = lambda x: mul(exact(Jm), x, 3)  # noqa: E731
    return add(Jx(add(X, scale(kappa, deriv))),
               mul(c, Jx(add(c, scale(kappa, z))), 2),
               scale(kappa, Jx(mul(z, c, 2))),
               scale(kappa, mul(Jx(add(om, c)), z, 2)),
               scale(gains.k_p, s), damp)


def state_error_inputs(omega, Omega_d) -> dict:
    """e_Q, e_c, e_omega when each form computes Q = R_dᵀR, c = QᵀΩ_d and ω = Ω − c from
    a state (rotations: |entries| ≤ 1, 3-term dots)."""
    e_Q = 3.0 * U
    Wd, w = float(np.linalg.norm(Omega_d)), float(np.linalg.norm(omega))
    e_c = (3.0 * U + 3.0 * e_Q) * Wd
    return {'e_Q': e_Q, 'e_c': e_c, 'e_omega': e_c + U * (2.0 * Wd + w)}


# ------------------------------------------------------------------------- mixer, eq. 44
def mixer_bounds(f: float, tau, mixer, e_f: float = 0.0, e_tau: float = 0.0) -> dict:
    """Bounds on ω̄² (per rotor), ω̄, and the produced f, τ of :meth:`Mixer.mix` at (f, τ).

    Every rotor value is a K⁻¹ row times [f, τ] (4 products, 3 sums), then, when
    saturated, at most ~12 more operations on quantities of size ≤ M' = M + (hi − lo) + hi
    (M = max_i Σ_j |K⁻¹_ij u_j|): the roll/pitch scale (hi − lo)/span amplifies the errors
    of the roll/pitch column at most 3×, and the yaw fraction α = (bound − w_j)/c_y,j none
    (|c_y,i| is the same for every rotor). So e(ω̄²) ≤ 3 · 16 u M'. The clip is
    1-Lipschitz; ω̄ = √ω̄² errs by e/(2√lo) + u ω̄; K ω̄² adds 4-term sums. Errors ``e_f``,
    ``e_tau`` of the inputs enter through |K⁻¹| (times the same 3)."""
    Ki, K = mixer.K_inv, mixer.K
    u = np.array([f, *tau], float)
    lo, hi = mixer.u_min, mixer.u_max
    M = float(np.max(np.abs(Ki) @ np.abs(u)))
    e_in = float(np.max(np.abs(Ki[:, 0]) * e_f + np.abs(Ki[:, 1:]).sum(axis=1) * e_tau))
    e_w = 3.0 * (16.0 * U * (M + (hi - lo) + hi) + e_in)
    e_omega = e_w / (2.0 * math.sqrt(max(lo, 1e-300))) + U * math.sqrt(hi)
    Kabs = np.abs(K)
    e_u = Kabs.sum(axis=1) * e_w + 3.0 * U * (Kabs @ np.full(4, max(hi, M)))
    return {'omega_sq': B(max(hi, M), e_w), 'omega_sq_unsat': B(M, 4.0 * U * M + e_in),
            'omega': B(math.sqrt(max(hi, M)), e_omega), 'f': B(0.0, float(e_u[0])),
            'tau': B(0.0, float(np.max(e_u[1:]))), 'band_margin': float(
                np.min(np.abs(np.concatenate([Ki @ u - lo, Ki @ u - hi]))))}


# -------------------------------------------------------------------------- Lee baseline
def lee_bound(Q, W, QtWd, QtdWd, J, kR, kW, e_Q: float = 0.0, e_c: float = 0.0,
              e_X: float | None = None) -> B:
    """Bound on τ = −k_R e_R − k_Ω e_Ω + Ω×JΩ − J(Ω × QᵀΩ_d − QᵀΩ̇_d) (core/laws/lee.py)."""
    nrm = _norm
    Jm = float(np.max(np.abs(np.asarray(J))))
    kR, kW = float(np.max(np.abs(kR))), float(np.max(np.abs(kW)))
    w = exact(nrm(W))
    c = B(nrm(QtWd), e_c)
    X = B(nrm(QtdWd), 3.0 * (U + e_Q) * nrm(QtdWd) if e_X is None else e_X)
    eR = B(1.0, 2.0 * e_Q + 2.0 * U)
    eW = add(w, c)
    JW = mul(exact(Jm), w, 3)
    return add(scale(kR, eR), scale(kW, eW), mul(w, JW, 2),
               mul(exact(Jm), add(mul(w, c, 2), X), 3))


# --------------------------------------------------------------- position law with history
class PositionBounds:
    """The errors (per form) of every output of one position controller's steps, with the
    finite-difference history of eq. (45): the R_d and Ω_d errors of the previous samples
    enter the next Ω_d, Ω̇_d. ``step`` → {'phi_c', 'f', 'R_d', 'Omega_d', 'dOmega_d'}:
    error bounds (multiply by 2·SAFETY for a comparison: :func:`tol`), and 'ambiguous':
    a clamp or the φ̄_c = 0 branch within round-off (the forms may decide differently)."""

    def __init__(self, m: float, g: float, gains, h: float):
        self.m, self.g, self.gains, self.h = m, g, gains, h
        self.reset()

    def reset(self):
        self.prev_eR = self.prev_eW = None
        self.prev_t = -math.inf

    def step(self, state, ref, out) -> dict:
        if state.t < self.prev_t:
            self.reset()
        self.prev_t = state.t
        b = position_law_bounds(self.m, self.g, self.gains, state, ref, out.s_d_branch)
        e = {k: b[k].e for k in ('phi_c', 'f', 'R_d')}
        if self.gains.omega_d_method == 'analytic':
            e['Omega_d'], e['dOmega_d'] = b['Omega_d'].e, b['dOmega_d'].e
        else:  # warm start: exact zeros until the history exists
            e['Omega_d'] = e['dOmega_d'] = 0.0
            if self.prev_eR is not None:
                theta = float(np.linalg.norm(out.Omega_d)) * self.h
                e_W, e_dW = finite_difference_bounds(b['R_d'].e, self.prev_eR, theta,
                                                     self.h, self.prev_eW)
                e['Omega_d'], e['dOmega_d'] = e_W, (0.0 if e_dW is None else e_dW)
                self.prev_eW = e_W
            self.prev_eR = b['R_d'].e
        f_raw = b['f_unclamped']
        e['ambiguous'] = (b['phi_norm'] < 1e-6 or min(
            abs(f_raw - self.gains.f_max), abs(f_raw - self.gains.f_min)) <= 2.0 * SAFETY * e['f'])
        return e


def attitude_input_errors(R_d_e: float, W_d_e: float, dW_d_e: float, Omega, Omega_d,
                          dOmega_d, omega) -> dict:
    """Errors of Q = R_dᵀR, c = QᵀΩ_d, QᵀΩ̇_d and ω = Ω − c in one form, when R_d, Ω_d, Ω̇_d
    carry the errors R_d_e (per entry), W_d_e, dW_d_e (3-term dots; |Q_ij| ≤ 1)."""
    nrm = _norm
    e_Q = 3.0 * U + 3.0 * R_d_e
    e_c = (3.0 * U + 3.0 * e_Q) * nrm(Omega_d) + W_d_e
    e_X = (3.0 * U + 3.0 * e_Q) * nrm(dOmega_d) + dW_d_e
    return {'e_Q': e_Q, 'e_c': e_c, 'e_X': e_X,
            'e_omega': e_c + U * (nrm(Omega) + nrm(omega))}


def principal_angle_error(e_Q: float) -> float:
    """Φ = atan2(‖(Q − Qᵀ)^∨‖/2, (tr Q − 1)/2) of a Q with entry errors e_Q: both arguments
    err by ≤ 3(e_Q + 2u) and the atan2 of a point at distance ≥ ... from 0 (‖Q‖ = 1 puts it
    on the unit circle) moves by at most that, plus ULP_FN u."""
    return 3.0 * (e_Q + 2.0 * U) * 2.0 + ULP_FN * U * math.pi


# ------------------------------------------------------------------ LGVI step, eq. (45)
def lgvi_step_errors(plant, state, nxt, f: float, tau) -> dict:
    """Errors (per form) of one LGVI step (core/plant/lgvi.py) from ``state`` with the wrench
    (f, τ) (identical inputs); ``nxt`` the step's result (its sizes).

    Implicit: the Newton solve stops when ‖G(f)‖_∞ ≤ newton_tol ‖a‖_∞ (a = hJΩ); G is
    formed to within ~20u(‖a‖ + 2 J_max ‖f‖); ∂G/∂f ≈ −2J + O(‖a‖) has its smallest
    singular value ≥ 2 J_min − 3‖a‖(1 + ‖f‖), so the Cayley vector f errs by
    (√3 newton_tol ‖a‖_∞ + that)/σ_min. Explicit: Rodrigues with sin (ULP_FN) of θ = h‖Ω‖.
    Then X = 2(f^ + f^f^)/(1 + fᵀf), R_{k+1} = R + R X, v_{k+1} = v − (h f/m) R_{k+1} e3
    + h g e3, b_{k+1} = b + h v, Π_{k+1} = Π + Xᵀ Π + h τ, Ω_{k+1} = J⁻¹ Π_{k+1}."""
    nrm = _norm
    h, m = plant.h, plant.mass
    Jd = np.abs(np.linalg.eigvalsh(np.asarray(plant.J, float)))
    Jmax, Jmin = float(Jd.max()), float(Jd.min())
    W = max(nrm(state.Omega), nrm(nxt.Omega))
    p = Jmax * W
    fc = 0.5 * h * W * 1.01                     # ‖Cayley vector‖ ≈ h‖Ω‖/2
    if getattr(plant, '_implicit', True):
        a = h * p
        sigma = 2.0 * Jmin - 3.0 * a * (1.0 + fc)
        e_fc = (math.sqrt(3.0) * plant.newton_tol * a + 20.0 * U * (a + 2.0 * Jmax * fc)) / sigma
        e_X = 2.0 * e_fc * (1.0 + 2.0 * fc) + 12.0 * U * (2.0 * fc)
    else:
        th = h * W
        e_X = 10.0 * ULP_FN * U * max(th, 1e-300) + 12.0 * U * th
    X = 2.0 * fc * (1.0 + fc)
    e_R = 3.0 * e_X + 4.0 * U * (1.0 + X)
    k = h * float(f) / m
    e_v = k * (3.0 * e_R + 3.0 * U) + 3.0 * U * (nrm(state.v) + k + h * plant.g)
    e_b = 2.0 * U * (nrm(state.b) + h * nrm(state.v))
    e_Pi = p * (3.0 * e_X + 3.0 * U * X) + 3.0 * U * (p + X * p + h * nrm(tau))
    e_W = e_Pi / Jmin * 3.0 + U * nrm(nxt.Omega)
    return {'R': e_R, 'v': e_v, 'b': e_b, 'Omega': e_W}


# ------------------------------------------------------------------------ rotor model
def rotor_model_errors(rotors, omega, omega_sq_cmd, e_c: float):
    """Bounds on the wrench K⟨ω²⟩ and on ω_{k+1} of one :meth:`RotorModel.step` from rotor
    speeds ``omega`` and the squared command, whose speeds c = √ω̄² err by ``e_c``.

    ω_{k+1} and ⟨ω²⟩ are convex combinations of ω_k, c (and ω_k², c ω_k, c²) with weights in
    [0, 1] (the exact lag over the step, a ramp phase likewise), so an error e_c of c moves
    ω_{k+1} by ≤ e_c and ⟨ω²⟩ by ≤ 2 s e_c, s = max(|ω_k|, c); the formula's own round-off
    is ≤ ~16 u s² (a dozen operations on terms ≤ s², exp and the weights to a few u). K adds
    4-term sums of |K| ⟨ω²⟩."""
    s = max(float(np.max(np.abs(omega))), math.sqrt(max(float(np.max(omega_sq_cmd)), 0.0)),
            rotors.hi)
    e_msq = 2.0 * s * e_c + 16.0 * U * s * s
    Kabs = np.abs(rotors.K)
    e_u = float(np.max(Kabs.sum(axis=1) * e_msq + 3.0 * U * (Kabs @ np.full(4, s * s))))
    return e_u, e_c + 8.0 * U * s


# -------------------------------------------------------------------- closed-loop replay
def _close(got, want, tol, what):
    d = float(np.max(np.abs(np.asarray(got, float) - np.asarray(want, float))))
    assert d <= tol, f'{what} differs by {d:.3e} > bound {tol:.3e}'


def replay_log(sc, log: dict, st, what: str = '') -> int:
    """A closed-loop log (one vehicle: arrays (steps + 1, ...) with the names of
    closed_loop.LOG_FIELDS) replayed through the stages ``st`` (closed_loop.Stages) step
    by step: each stage gets the log's own inputs at t_k — the position stage the logged
    state (its s_d and finite-difference history fed the logged states), the attitude
    stage that state and the logged target, the mixer the logged (f, τ), the actuators
    (core/plant: ideal, or the rotor model from the logged rotor state
    ``rotor_speed_plant``) the mixer's output, the plant step the state and the logged
    applied wrench — and must give the logged outputs to within
    the first-order round-off bound of that one stage. A difference cannot grow (each step
    starts from the logged state), so the bounds hold on any CPU and over any horizon,
    however the closed loop amplifies round-off. Decisions (s_d branch, saturation) must
    be equal except where the deciding quantity is within its bound of the threshold.
    Returns the number of samples not compared: a thrust clamp, or eq. (32) at s_K or ψ,
    within round-off of a decision of the law."""
    h = sc.sim.h
    J = sc.vehicle.J
    lee = isinstance(st.attitude, LeeAttitudeController)
    pos_bounds = PositionBounds(sc.vehicle.mass, sc.vehicle.g, sc.position, h)
    skipped = 0
    steps = len(log['b']) - 1
    row = lambda name, k: log[name][k]  # noqa: E731
    rotors = Plant.from_scenario(sc).rotors  # the simulated rotors (None: ideal actuators)
    mixer_band = rotors is not None and rotors.instant and (
        (rotors.lo, rotors.hi) == (st.mixer.rotor.omega_min, st.mixer.rotor.omega_max))
    w_plant = None
    if rotors is not None and not mixer_band:
        w_plant = tuple(float(x) for x in row('rotor_speed_plant', 0))
    for k in range(steps + 1):
        at = f'{what} k = {k}'
        state = RigidBodyState(R=row('R', k), b=row('b', k), v=row('v', k),
                               Omega=row('Omega', k), t=k * h)
        # position law, eq. (17)–(21), its own history fed the logged states
        ref = with_heading(st.trajectory.sample(state.t), st.default_yaw)
        tg = st.position.update(state, ref)
        e = pos_bounds.step(state, ref, tg)
        assert row('s_d_branch', k) == tg.s_d_branch, at
        # b − b_d, v − v_d: the same subtraction of the same numbers
        assert np.array_equal(row('pos_err', k), state.b - ref.b), at
        assert np.array_equal(row('vel_err', k), state.v - ref.v), at
        if e['ambiguous']:  # a thrust clamp within round-off: ḟ may differ
            skipped += 1
        else:
            for name, key in (('phi_c', 'phi_c'), ('f_cmd', 'f'), ('R_d', 'R_d'),
                              ('Omega_d', 'Omega_d'), ('dOmega_d', 'dOmega_d')):
                _close(row(name, k), getattr(tg, key), 2.0 * SAFETY * e[key], f'{at}: {name}')
        # attitude law on the logged target: Q = R_dᵀR, ω and QᵀΩ_d from the state
        tg = AttitudeTarget(R_d=row('R_d', k), Omega_d=row('Omega_d', k),
                            dOmega_d=row('dOmega_d', k), phi_c=row('phi_c', k),
                            f=float(row('f_cmd', k)))
        tau = st.attitude.update(state, tg)
        Q, om = attitude_errors(state.R, state.Omega, tg.R_d, tg.Omega_d)
        ein = attitude_input_errors(0.0, 0.0, 0.0, state.Omega, tg.Omega_d, tg.dOmega_d,
                                    om)
        c, X = Q.T @ tg.Omega_d, Q.T @ tg.dOmega_d
        if lee:
            kR, kW = st.attitude.gains.diag()
            b_tau = lee_bound(Q, state.Omega, c, X, J, kR, kW, e_Q=ein['e_Q'],
                              e_c=ein['e_c'], e_X=ein['e_X'])
        else:
            b_tau = torque_bound(Q, om, c, X, J, sc.attitude, **ein)
        if math.isfinite(b_tau.e):
            _close(row('tau_cmd', k), tau, 2.0 * SAFETY * b_tau.e, f'{at}: tau_cmd')
        else:  # s_K or ψ within round-off of 0 (ε = 0): eq. (32) decides there
            skipped += 1
        _close(row('Phi', k), principal_angle(Q),
               2.0 * SAFETY * principal_angle_error(ein['e_Q']), f'{at}: Phi')
        # mixer, eq. (44), on the logged command
        f, tau = float(row('f_cmd', k)), row('tau_cmd', k)
        mix = st.mixer.mix(f, tau)
        bm = mixer_bounds(f, tau, st.mixer)
        if bm['band_margin'] > 2.0 * SAFETY * bm['omega_sq_unsat'].e:
            assert row('saturated', k) == float(mix.saturated), at
        _close(row('rotor_speed', k), mix.omega, 2.0 * SAFETY * bm['omega'].e,
               f'{at}: rotor_speed')
        # the actuators (core/plant): the wrench applied over [t_k, t_k+1]
        if rotors is None:  # ideal: (f, τ) as commanded, the same numbers
            assert float(row('f_applied', k)) == f, at
            assert np.array_equal(row('tau_applied', k), tau), at
        elif mixer_band:  # instantaneous rotors in the mixer's band: the mixer's K ω̄²
            for name, key in (('f_applied', 'f'), ('tau_applied', 'tau')):
                _close(row(name, k), getattr(mix, key), 2.0 * SAFETY * bm[key].e,
                       f'{at}: {name}')
        else:  # the rotor model from the logged rotor state and the mixer's ω̄²
            e_u, e_nxt = rotor_model_errors(rotors, w_plant, mix.omega_sq, bm['omega'].e)
            nxt_w, msq = rotors.step(w_plant, *mix.omega_sq.tolist())
            fa, *ta = rotors.wrench(*msq)
            _close(row('f_applied', k), fa, 2.0 * SAFETY * e_u, f'{at}: f_applied')
            _close(row('tau_applied', k), ta, 2.0 * SAFETY * e_u, f'{at}: tau_applied')
        if k == steps:
            break
        if rotors is not None and not mixer_band:
            w_plant = tuple(float(x) for x in row('rotor_speed_plant', k + 1))
            _close(w_plant, nxt_w, 2.0 * SAFETY * e_nxt, f'{at}: next rotor_speed_plant')
        # eq. (45) from this state with the logged applied wrench
        fa, taua = float(row('f_applied', k)), row('tau_applied', k)
        nxt = st.plant.step(state, fa, taua)
        ep = lgvi_step_errors(st.plant, state, nxt, fa, taua)
        for name in ('R', 'b', 'v', 'Omega'):
            _close(row(name, k + 1), getattr(nxt, name), 2.0 * SAFETY * ep[name],
                   f'{at}: next {name}')
    return skipped
