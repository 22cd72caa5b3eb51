"""Lie group variational integrator (LGVI) of the rigid-body quadrotor, eq. (45).

Core frame: NED inertial (e3 points down, gravity is +m g e3), FRD body. The thrust
magnitude f ≥ 0 acts along −b3, i.e. the force on the vehicle is −f R e3 in NED.

Discrete equations of motion (paper §6.1, eq. 45; Lee, Leok & McClamroch 2010)::

    R_{k+1}   = R_k F_k
    b_{k+1}   = h R_k ν_k + b_k
    m ν_{k+1} = m F_kᵀ ν_k + h m g R_{k+1}ᵀ e3 − h f_k e3
    J Ω_{k+1} = F_kᵀ J Ω_k + h τ_k

with ν = Rᵀ v the body-frame velocity. F_k ∈ SO(3) is the relative rotation over one
step. The variational integrator obtains it from the implicit equation

    h (J Ω_k)^ = F_k J_d − J_d F_kᵀ,      J_d = tr(J)/2 · I − J,          (LLM 2010)

solved here by Newton's method on the Cayley vector (:func:`solve_F_implicit`). The paper
instead prints F_k ≈ exp(h Ω_k^) (:func:`solve_F_explicit`), which is only a first-order
approximation of that solution: it is not the variational integrator and loses its
energy behaviour (NOTES.md item 10: for the torque-free body with the paper's J,
Ω(0) = [0.3, 2.0, 0.1] rad/s, h = 0.01 s, over 100 s the explicit F drifts ~1.6 % in
energy, the implicit one keeps it at round-off, ~1e-14 here). Both keep R on SO(3) to
round-off, since F is a rotation by construction and R is never re-projected.

Round-off is handled so that it does not drift: the rotation enters as the small
increment X = F − I (R_{k+1} = R_k + R_k X_k), the Newton tolerance is relative to
|h J Ω|, and Ω = J⁻¹(J Ω) is recovered by division rather than by a rounded J⁻¹ (each of
the three alternatives left a measurable secular drift of 1e-13…5e-11 over 1e4 steps).

Everything here is pure numpy / Python floats; no ROS imports. The single-vehicle path
is written out in scalar arithmetic because numpy's generic routines cost several µs
per call on 3-vectors (STYLE.md habit 7); :meth:`LGVI.step_wrench_batch` is the
vectorised path over N vehicles and is tested against :meth:`LGVI.step`.
"""
from __future__ import annotations

import math

import numpy as np

from ..types import RigidBodyState

__all__ = [
    'solve_F_implicit', 'solve_F_explicit', 'cayley_so3', 'lgvi_residual',
    'rigid_body_energy', 'spatial_angular_momentum', 'LGVI',
]

METHODS = ('implicit', 'explicit')


# ---------------------------------------------------------------------------------------
# Scalar kernels (Python floats). The inertia enters the Newton kernel as the 6 distinct
# entries (m00, m01, m02, m11, m12, m22) of the symmetric matrix 2 J.
# ---------------------------------------------------------------------------------------

def _newton_cayley(m00, m01, m02, m11, m12, m22, a0, a1, a2, f0, f1, f2, tol, max_iter):
    """Newton iteration for the Cayley vector f of the implicit LGVI equation.

    Solves G(f) = a + a × f + f (fᵀ a) − 2 J f = 0 with a = h J Ω (N·m·s), which is
    h (JΩ)^ = F J_d − J_d Fᵀ written for F = (I + f^)(I − f^)⁻¹. Jacobian:
    ∂G/∂f = a^ + (fᵀa) I + f aᵀ − 2 J, inverted by its adjugate. Converged when
    ‖G‖_∞ ≤ tol · ‖a‖_∞: the rounding of G scales with |a|, and an absolute 1e-14 at the
    quadrotor's |a| ~ 2e-3 N·m·s would leave a relative error of ~1e-11 per step in F, which
    adds up to an energy drift of ~5e-11 over 1e4 steps (measured).

    Returns (f0, f1, f2, iterations, residual ‖G‖_∞).
    """
    t = tol * max(abs(a0), abs(a1), abs(a2))
    it = 0
    while True:
        s = f0 * a0 + f1 * a1 + f2 * a2
        g0 = a0 + a1 * f2 - a2 * f1 + f0 * s - (m00 * f0 + m01 * f1 + m02 * f2)
        g1 = a1 + a2 * f0 - a0 * f2 + f1 * s - (m01 * f0 + m11 * f1 + m12 * f2)
        g2 = a2 + a0 * f1 - a1 * f0 + f2 * s - (m02 * f0 + m12 * f1 + m22 * f2)
        if -t <= g0 <= t and -t <= g1 <= t and -t <= g2 <= t:
            return f0, f1, f2, it, max(abs(g0), abs(g1), abs(g2))
        if it >= max_iter:
            res = max(abs(g0), abs(g1), abs(g2))
            raise RuntimeError(
                f'LGVI Newton solve for F did not converge: residual {res:.3e} > '
                f'tolerance {t:.3e} after {it} iterations (h J Omega = '
                f'[{a0:.6g}, {a1:.6g}, {a2:.6g}] N m s); reduce h or check J')
        # D = a^ + s I + f aᵀ − 2 J
        d00 = s + f0 * a0 - m00
        d01 = f0 * a1 - a2 - m01
        d02 = f0 * a2 + a1 - m02
        d10 = f1 * a0 + a2 - m01
        d11 = s + f1 * a1 - m11
        d12 = f1 * a2 - a0 - m12
        d20 = f2 * a0 - a1 - m02
        d21 = f2 * a1 + a0 - m12
        d22 = s + f2 * a2 - m22
        # Δ = −adj(D) G / det D
        c00 = d11 * d22 - d12 * d21
        c01 = d02 * d21 - d01 * d22
        c02 = d01 * d12 - d02 * d11
        det = d00 * c00 + d10 * c01 + d20 * c02
        if det == 0.0 or not math.isfinite(det):
            res = max(abs(g0), abs(g1), abs(g2))
            raise RuntimeError(
                f'LGVI Newton solve for F: singular or non-finite Jacobian (det = {det}) '
                f'at residual {res:.3e} after {it} iterations; reduce h or check J')
        k = -1.0 / det
        f0 += k * (c00 * g0 + c01 * g1 + c02 * g2)
        f1 += k * ((d12 * d20 - d10 * d22) * g0 + (d00 * d22 - d02 * d20) * g1
                   + (d02 * d10 - d00 * d12) * g2)
        f2 += k * ((d10 * d21 - d11 * d20) * g0 + (d01 * d20 - d00 * d21) * g1
                   + (d00 * d11 - d01 * d10) * g2)
        it += 1


def _cayley_increment(f0, f1, f2):
    """X = F − I for the Cayley rotation F = (I + f^)(I − f^)⁻¹, as 9 floats, row-major.

    F = ((1 − fᵀf) I + 2 f fᵀ + 2 f^)/(1 + fᵀf), hence X = 2 (f^ + f^ f^)/(1 + fᵀf).
    Working with the small increment X (|X| ~ h|Ω|) instead of F keeps the rounding of
    R_k F_k and F_kᵀ Π_k at eps·|X| plus one final addition, which removes a systematic
    drift of ~1e-17 per step in |Π| that F ≈ I stored in full carries.
    """
    t2 = f0 * f0 + f1 * f1 + f2 * f2
    k2 = 2.0 / (1.0 + t2)
    s00 = f0 * f0 - t2
    s11 = f1 * f1 - t2
    s22 = f2 * f2 - t2
    s01 = f0 * f1
    s02 = f0 * f2
    s12 = f1 * f2
    return (k2 * s00, k2 * (s01 - f2), k2 * (s02 + f1),
            k2 * (s01 + f2), k2 * s11, k2 * (s12 - f0),
            k2 * (s02 - f1), k2 * (s12 + f0), k2 * s22)


def _rodrigues_increment(p0, p1, p2):
    """X = exp(p^) − I = a p^ + b p^ p^ as 9 floats, row-major.

    b = (1 − cos θ)/θ² is evaluated as 2 sin²(θ/2)/θ²: the cancellation in 1 − cos θ at
    θ = h|Ω| ~ 0.05 costs ~1e-13 relative in b, which is a systematic loss of orthogonality
    of ~3e-17 per step (3e-12 after 1e5 steps, measured) that the sine form avoids.
    """
    th2 = p0 * p0 + p1 * p1 + p2 * p2
    if th2 < 1e-12:
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        sh = math.sin(0.5 * th)
        b = 2.0 * sh * sh / th2
    return (b * (p0 * p0 - th2), -a * p2 + b * p0 * p1, a * p1 + b * p0 * p2,
            a * p2 + b * p0 * p1, b * (p1 * p1 - th2), -a * p0 + b * p1 * p2,
            -a * p1 + b * p0 * p2, a * p0 + b * p1 * p2, b * (p2 * p2 - th2))


def _one_plus(x):
    return np.array(x).reshape(3, 3) + np.eye(3)


# ---------------------------------------------------------------------------------------
# Public pure functions
# ---------------------------------------------------------------------------------------

def _check_inertia(J) -> np.ndarray:
    """Return J as a float (3, 3) array or raise ValueError naming 'J'."""
    try:
        J = np.array(J, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f'J must be a 3x3 numeric matrix (kg m^2): {exc}') from None
    if J.shape != (3, 3):
        raise ValueError(f'J must be a 3x3 matrix (kg m^2), got shape {J.shape}')
    if not np.all(np.isfinite(J)):
        raise ValueError(f'J must be finite, got {J.tolist()}')
    scale = float(np.max(np.abs(J)))
    if np.max(np.abs(J - J.T)) > 1e-12 * max(scale, 1e-300):
        raise ValueError(f'J must be symmetric, got {J.tolist()}')
    J = 0.5 * (J + J.T)
    if scale == 0.0 or float(np.min(np.linalg.eigvalsh(J))) <= 0.0:
        raise ValueError(
            f'J must be positive definite, got eigenvalues {np.linalg.eigvalsh(J).tolist()}')
    return J


def _ldl_constants(J):
    """Constants of Gaussian elimination (no pivoting; J is SPD) for solving J x = q.

    Returns (l10, l20, l21, u01, u02, u11, u12, u22, u00): forward multipliers and the
    upper-triangular factor. A diagonal J gives l = 0, u = J, so the solve is x_i = q_i/J_ii.
    Solving by division instead of multiplying by a rounded J⁻¹ matters here: a rounded
    J⁻¹ is a fixed relative error that the Π = JΩ → Ω = J⁻¹Π round trip applies at every
    step, a systematic drift of |Π| and energy of ~1e-16 per step (1e-12 over 1e4 steps);
    division leaves an unbiased ~1e-16 random walk.
    """
    j00, j01, j02 = float(J[0, 0]), float(J[0, 1]), float(J[0, 2])
    j11, j12, j22 = float(J[1, 1]), float(J[1, 2]), float(J[2, 2])
    l10 = j01 / j00
    l20 = j02 / j00
    u11 = j11 - l10 * j01
    u12 = j12 - l10 * j02
    u22a = j22 - l20 * j02
    l21 = u12 / u11
    u22 = u22a - l21 * u12
    return (l10, l20, l21, j01, j02, u11, u12, u22, j00)


def cayley_so3(f) -> np.ndarray:
    """Rotation of a Cayley vector: F = (I + f^)(I − f^)⁻¹, (3,) → (3, 3).

    f = tan(θ/2) n for a rotation by θ about the unit axis n.
    """
    return _one_plus(_cayley_increment(float(f[0]), float(f[1]), float(f[2])))


def solve_F_implicit(J, Omega, h, tol: float = 1e-14, max_iter: int = 20):
    """Relative rotation F_k of the variational integrator (LLM 2010; used by eq. 45).

    Solves ``h (J Ω)^ = F J_d − J_d Fᵀ``, ``J_d = tr(J)/2 · I − J``, for F ∈ SO(3) by
    Newton's method on the Cayley vector f, F = (I + f^)(I − f^)⁻¹, where the equation
    reads ``hΠ + hΠ × f + f (fᵀ hΠ) − 2 J f = 0`` (Π = J Ω). Initial guess f = hΩ/2
    (F ≈ exp(hΩ^) to first order); analytic Jacobian.

    Parameters
    ----------
    J : (3, 3) inertia, body FRD, kg m² (symmetric positive definite).
    Omega : (3,) body angular velocity Ω_k, FRD, rad/s.
    h : time step, s.
    tol : relative tolerance: converged when the residual of the vector equation satisfies
        ‖·‖_∞ ≤ tol · ‖hΠ‖_∞ (for a quadrotor |hΠ| ≪ 1 N·m·s, so this is also far below
        an absolute tol); the matrix-equation residual is then below it as well.
    max_iter : maximum number of Newton updates.

    Returns
    -------
    (F, iterations) : F (3, 3) ∈ SO(3); the number of Newton updates performed.

    Raises RuntimeError (stating the residual) if Newton does not converge.
    """
    J = _check_inertia(J)
    h = _positive_finite(h, 'h', 's')
    tol = _positive_finite(tol, 'tol', '1')
    w0, w1, w2 = _vec3(np.asarray(Omega, dtype=float), 'Omega')
    a0 = h * (J[0, 0] * w0 + J[0, 1] * w1 + J[0, 2] * w2)
    a1 = h * (J[1, 0] * w0 + J[1, 1] * w1 + J[1, 2] * w2)
    a2 = h * (J[2, 0] * w0 + J[2, 1] * w1 + J[2, 2] * w2)
    f0, f1, f2, it, _ = _newton_cayley(
        2.0 * J[0, 0], 2.0 * J[0, 1], 2.0 * J[0, 2], 2.0 * J[1, 1], 2.0 * J[1, 2], 2.0 * J[2, 2],
        a0, a1, a2, 0.5 * h * w0, 0.5 * h * w1, 0.5 * h * w2, float(tol), int(max_iter))
    return _one_plus(_cayley_increment(f0, f1, f2)), it


def solve_F_explicit(Omega, h) -> np.ndarray:
    """The paper's approximation F_k = exp(h Ω_k^) (text under eq. 45), (3, 3).

    Not the variational integrator's F (see :func:`solve_F_implicit`, NOTES.md item 10).
    Omega: (3,) body rad/s; h: s.
    """
    h = float(h)
    return _one_plus(_rodrigues_increment(h * float(Omega[0]), h * float(Omega[1]),
                                          h * float(Omega[2])))


def lgvi_residual(J, Omega, h, F) -> float:
    """‖h (JΩ)^ − (F J_d − J_d Fᵀ)‖_max: how well F satisfies the implicit equation, N·m·s."""
    J = np.asarray(J, dtype=float)
    F = np.asarray(F, dtype=float)
    Jd = 0.5 * np.trace(J) * np.eye(3) - J
    p = h * (J @ np.asarray(Omega, dtype=float))
    P = np.array([[0.0, -p[2], p[1]], [p[2], 0.0, -p[0]], [-p[1], p[0], 0.0]])
    return float(np.max(np.abs(P - (F @ Jd - Jd @ F.T))))


def rigid_body_energy(J, Omega) -> float:
    """Rotational kinetic energy ½ Ωᵀ J Ω, J (3, 3) kg m², Ω (3,) body rad/s → J (joule)."""
    Omega = np.asarray(Omega, dtype=float)
    return 0.5 * float(Omega @ (np.asarray(J, dtype=float) @ Omega))


def spatial_angular_momentum(R, J, Omega) -> np.ndarray:
    """Angular momentum in the inertial frame, R J Ω (3,), NED, N·m·s.

    Conserved exactly by eq. (45) without torque, since R_{k+1} J Ω_{k+1} =
    R_k F_k F_kᵀ J Ω_k (for either choice of F).
    """
    return np.asarray(R, dtype=float) @ (np.asarray(J, dtype=float) @
                                         np.asarray(Omega, dtype=float))


def _positive_finite(value, name: str, unit: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be a number ({unit}), got {value!r}') from None
    if not math.isfinite(x) or x <= 0.0:
        raise ValueError(f'{name} must be finite and > 0 ({unit}), got {value!r}')
    return x


def _vec3(x, name: str):
    """Three Python floats of a finite 3-vector, or ValueError naming the argument."""
    if isinstance(x, np.ndarray):
        if x.shape != (3,):
            raise ValueError(f'{name} must have shape (3,), got {x.shape}')
        x0, x1, x2 = x.tolist()
    else:
        try:
            x0, x1, x2 = x
            x0, x1, x2 = float(x0), float(x1), float(x2)
        except (TypeError, ValueError):
            raise ValueError(f'{name} must be a 3-vector of numbers, got {x!r}') from None
    if not (math.isfinite(x0) and math.isfinite(x1) and math.isfinite(x2)):
        raise ValueError(f'{name} must be finite, got {[x0, x1, x2]}')
    return x0, x1, x2


# ---------------------------------------------------------------------------------------
# Integrator object
# ---------------------------------------------------------------------------------------

class LGVI:
    """One-step map of the quadrotor dynamics, eq. (45), with injected parameters.

    The object holds only constants (and the diagnostic :attr:`last_newton_iterations`);
    the vehicle state goes in and out of :meth:`step`.

    Parameters
    ----------
    mass : m, kg (> 0).
    J : (3, 3) inertia about the centre of mass, body FRD, kg m² (symmetric positive
        definite). The paper's vehicle: diag(0.0820, 0.0845, 0.1377) (NOTES.md item 1).
    h : fixed step h = t_{k+1} − t_k, s (> 0).
    g : gravitational acceleration, m/s² (along +e3 = down).
    method : ``'implicit'`` (default) solves h (JΩ_k)^ = F_k J_d − J_d F_kᵀ for F_k —
        the variational integrator, which conserves the free body's energy to round-off
        (~1e-14 relative over 1e4 steps); ``'explicit'`` uses the paper's printed
        F_k = exp(hΩ_k^), which drifts in energy by ~1.6 % over 100 s on the NOTES.md
        item 10 case, and is kept to reproduce the paper.
    newton_tol : relative Newton residual tolerance of the implicit solve (see
        :func:`solve_F_implicit`).
    newton_max_iter : maximum Newton updates per step.
    """

    def __init__(self, mass, J, h, g=9.81, method='implicit', newton_tol=1e-14,
                 newton_max_iter=20):
        self.mass = _positive_finite(mass, 'mass', 'kg')
        self.J = _check_inertia(J)
        self.h = _positive_finite(h, 'h', 's')
        try:
            self.g = float(g)
        except (TypeError, ValueError):
            raise ValueError(f'g must be a number (m/s^2), got {g!r}') from None
        if not math.isfinite(self.g):
            raise ValueError(f'g must be finite (m/s^2), got {g!r}')
        if method not in METHODS:
            raise ValueError(f'method must be one of {METHODS}, got {method!r}')
        self.method = method
        self.newton_tol = _positive_finite(newton_tol, 'newton_tol', '1')
        if (isinstance(newton_max_iter, bool)
                or not isinstance(newton_max_iter, (int, np.integer)) or newton_max_iter < 1):
            raise ValueError(f'newton_max_iter must be an integer >= 1, got {newton_max_iter!r}')
        self.newton_max_iter = int(newton_max_iter)
        J = self.J
        self._j = (J[0, 0], J[0, 1], J[0, 2], J[1, 1], J[1, 2], J[2, 2])
        self._2j = tuple(2.0 * x for x in self._j)
        self._ldl = _ldl_constants(J)
        self._implicit = method == 'implicit'
        #: Newton updates used by the last implicit step (max over vehicles for the
        #: batch path); 0 for the explicit method.
        self.last_newton_iterations = 0

    def __repr__(self) -> str:
        return (f'LGVI(mass={self.mass}, J={self.J.tolist()}, h={self.h}, g={self.g}, '
                f'method={self.method!r})')

    def step(self, state: RigidBodyState, f, tau, force_ext_ned=None,
             torque_ext_frd=None) -> RigidBodyState:
        """Advance one step h by eq. (45).

        Parameters
        ----------
        state : RigidBodyState at t_k (R body FRD → NED, b NED m, v inertial NED m/s,
            Ω body FRD rad/s). R must be a rotation; it is not re-projected.
        f : thrust magnitude f_k along −b3, N (held over the step).
        tau : (3,) control torque τ_k, body FRD, N·m.
        force_ext_ned : optional (3,) external force, inertial NED, N; enters the
            translational equation as + h R_{k+1}ᵀ force_ext_ned.
        torque_ext_frd : optional (3,) external torque, body FRD, N·m; enters as + h τ_ext.

        Returns
        -------
        RigidBodyState at t_{k+1} = t_k + h. The velocity is stored inertial, v = R ν.
        The translational rows are evaluated in the inertial frame,
        v_{k+1} = R_{k+1} ν_{k+1} = v_k + h g e3 − (h f/m) R_{k+1} e3 (+ h F_ext/m),
        b_{k+1} = b_k + h v_k, which is eq. (45) multiplied by R_{k+1}/m using
        F_k F_kᵀ = I (it skips two round-off-carrying rotations).
        """
        h = self.h
        try:
            fk = float(f)
        except (TypeError, ValueError):
            raise ValueError(f'f must be a number (N), got {f!r}') from None
        if not math.isfinite(fk):
            raise ValueError(f'f must be finite (N), got {f!r}')
        t0, t1, t2 = _vec3(tau, 'tau')
        if torque_ext_frd is not None:
            e0, e1, e2 = _vec3(torque_ext_frd, 'torque_ext_frd')
            t0 += e0
            t1 += e1
            t2 += e2
        if force_ext_ned is not None:
            x0, x1, x2 = _vec3(force_ext_ned, 'force_ext_ned')
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = state.R.tolist()
        b0, b1, b2 = state.b.tolist()
        v0, v1, v2 = state.v.tolist()
        w0, w1, w2 = state.Omega.tolist()
        if not math.isfinite(r00 + r01 + r02 + r10 + r11 + r12 + r20 + r21 + r22
                             + b0 + b1 + b2 + v0 + v1 + v2 + w0 + w1 + w2 + state.t):
            state.check_finite('state')  # names the field; passes only on overflow

        j00, j01, j02, j11, j12, j22 = self._j
        p0 = j00 * w0 + j01 * w1 + j02 * w2  # Π = J Ω
        p1 = j01 * w0 + j11 * w1 + j12 * w2
        p2 = j02 * w0 + j12 * w1 + j22 * w2
        if self._implicit:
            c0, c1, c2, it, _ = _newton_cayley(
                *self._2j, h * p0, h * p1, h * p2,
                0.5 * h * w0, 0.5 * h * w1, 0.5 * h * w2,
                self.newton_tol, self.newton_max_iter)
            X00, X01, X02, X10, X11, X12, X20, X21, X22 = _cayley_increment(c0, c1, c2)
            self.last_newton_iterations = it
        else:
            X00, X01, X02, X10, X11, X12, X20, X21, X22 = _rodrigues_increment(
                h * w0, h * w1, h * w2)
            self.last_newton_iterations = 0

        # R_{k+1} = R_k F_k = R_k + R_k X_k
        n00 = r00 + (r00 * X00 + r01 * X10 + r02 * X20)
        n01 = r01 + (r00 * X01 + r01 * X11 + r02 * X21)
        n02 = r02 + (r00 * X02 + r01 * X12 + r02 * X22)
        n10 = r10 + (r10 * X00 + r11 * X10 + r12 * X20)
        n11 = r11 + (r10 * X01 + r11 * X11 + r12 * X21)
        n12 = r12 + (r10 * X02 + r11 * X12 + r12 * X22)
        n20 = r20 + (r20 * X00 + r21 * X10 + r22 * X20)
        n21 = r21 + (r20 * X01 + r21 * X11 + r22 * X21)
        n22 = r22 + (r20 * X02 + r21 * X12 + r22 * X22)

        # translational rows in NED: thrust −f R_{k+1} e3, gravity +m g e3
        k = h * fk / self.mass
        a0 = -k * n02
        a1 = -k * n12
        a2 = h * self.g - k * n22
        if force_ext_ned is not None:
            km = h / self.mass
            a0 += km * x0
            a1 += km * x1
            a2 += km * x2

        # J Ω_{k+1} = F_kᵀ J Ω_k + h τ_k = Π_k + (X_kᵀ Π_k + h τ_k)
        q0 = p0 + (X00 * p0 + X10 * p1 + X20 * p2 + h * t0)
        q1 = p1 + (X01 * p0 + X11 * p1 + X21 * p2 + h * t1)
        q2 = p2 + (X02 * p0 + X12 * p1 + X22 * p2 + h * t2)
        # Ω_{k+1} = J⁻¹ q by elimination (see _ldl_constants): for a diagonal J this is
        # q_i / J_ii exactly, whose round trip J (q / J) returns q to the last bit on average
        l10, l20, l21, u01, u02, u11, u12, u22, u00 = self._ldl
        y1 = q1 - l10 * q0
        o2 = (q2 - l20 * q0 - l21 * y1) / u22
        o1 = (y1 - u12 * o2) / u11
        o0 = (q0 - u01 * o1 - u02 * o2) / u00

        return RigidBodyState(
            R=np.array(((n00, n01, n02), (n10, n11, n12), (n20, n21, n22))),
            b=np.array((b0 + h * v0, b1 + h * v1, b2 + h * v2)),
            v=np.array((v0 + a0, v1 + a1, v2 + a2)),
            Omega=np.array((o0, o1, o2)),
            t=state.t + h,
        )

    def step_wrench_batch(self, R, b, v, Omega, f, tau, force_ext_ned=None,
                          torque_ext_frd=None):
        """Eq. (45) for N vehicles at once (same constants), vectorised over the first axis.

        Parameters
        ----------
        R : (N, 3, 3) body FRD → NED; b : (N, 3) NED m; v : (N, 3) inertial NED m/s;
        Omega : (N, 3) body FRD rad/s; f : (N,) thrust along −b3, N; tau : (N, 3) body
        torque, N·m; force_ext_ned, torque_ext_frd : optional (N, 3) as in :meth:`step`.

        Returns
        -------
        (R, b, v, Omega) at t_{k+1}, new arrays of the same shapes. The implicit Newton
        iteration runs on all vehicles together until every one has converged;
        :attr:`last_newton_iterations` is that common count. Agrees with :meth:`step`
        to ~1e-15 (measured max 4e-16 on 1000 random states). Cost ≈ 1.6 µs per vehicle
        at N = 1000 (≈ 0.3 ms fixed overhead per call).
        """
        R = self._batch_array(R, 'R', (3, 3))
        n = R.shape[0]
        b = self._batch_array(b, 'b', (3,), n)
        v = self._batch_array(v, 'v', (3,), n)
        W = self._batch_array(Omega, 'Omega', (3,), n)
        fk = self._batch_array(f, 'f', (), n)
        T = self._batch_array(tau, 'tau', (3,), n)
        if torque_ext_frd is not None:
            T = T + self._batch_array(torque_ext_frd, 'torque_ext_frd', (3,), n)
        h, J = self.h, self.J

        P = W @ J  # Π = J Ω per row (J symmetric)
        if self._implicit:
            X = self._cayley_increment_batch(self._newton_batch(h * P, 0.5 * h * W))
        else:
            X = self._rodrigues_increment_batch(h * W)
            self.last_newton_iterations = 0

        Rn = R + R @ X  # R_k F_k with F_k = I + X_k
        acc = (-(h / self.mass) * fk)[:, None] * Rn[:, :, 2]
        acc[:, 2] += h * self.g
        if force_ext_ned is not None:
            acc += (h / self.mass) * self._batch_array(force_ext_ned, 'force_ext_ned', (3,), n)
        Q = P + (np.einsum('nji,nj->ni', X, P) + h * T)  # F_kᵀ Π_k + h τ_k
        l10, l20, l21, u01, u02, u11, u12, u22, u00 = self._ldl
        y1 = Q[:, 1] - l10 * Q[:, 0]
        Wn = np.empty_like(Q)
        Wn[:, 2] = (Q[:, 2] - l20 * Q[:, 0] - l21 * y1) / u22
        Wn[:, 1] = (y1 - u12 * Wn[:, 2]) / u11
        Wn[:, 0] = (Q[:, 0] - u01 * Wn[:, 1] - u02 * Wn[:, 2]) / u00
        return Rn, b + h * v, v + acc, Wn

    # -- batch helpers ---------------------------------------------------------------

    @staticmethod
    def _batch_array(x, name, tail, n=None):
        try:
            a = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f'{name} must be a numeric array') from None
        if a.ndim != 1 + len(tail) or a.shape[1:] != tail or (n is not None and a.shape[0] != n):
            want = ('N',) + tail if n is None else (n,) + tail
            raise ValueError(f'{name} must have shape {want}, got {a.shape}')
        if not np.all(np.isfinite(a)):
            bad = np.flatnonzero(~np.all(np.isfinite(a.reshape(a.shape[0], -1)), axis=1))
            raise ValueError(f'{name} must be finite (non-finite rows {bad[:10].tolist()})')
        return a

    def _newton_batch(self, A, Fv):
        """Vectorised :func:`_newton_cayley`: A = hΠ (N, 3), initial Cayley vectors Fv."""
        J = self.J
        tol = self.newton_tol * np.max(np.abs(A), axis=1)
        eye = np.eye(3)
        Ahat = np.zeros(A.shape + (3,))
        Ahat[:, 0, 1], Ahat[:, 0, 2] = -A[:, 2], A[:, 1]
        Ahat[:, 1, 0], Ahat[:, 1, 2] = A[:, 2], -A[:, 0]
        Ahat[:, 2, 0], Ahat[:, 2, 1] = -A[:, 1], A[:, 0]
        base = Ahat - 2.0 * J
        it = 0
        while True:
            s = np.sum(Fv * A, axis=1)
            G = A + np.cross(A, Fv) + Fv * s[:, None] - 2.0 * (Fv @ J)
            res = np.max(np.abs(G), axis=1)
            if np.all(res <= tol):
                self.last_newton_iterations = it
                return Fv
            if it >= self.newton_max_iter or not np.all(np.isfinite(res)):
                worst = int(np.argmax(np.where(np.isfinite(res), res, np.inf)))
                raise RuntimeError(
                    f'LGVI batch Newton solve for F did not converge after {it} iterations: '
                    f'max residual {res[worst]:.3e} (vehicle {worst}) > tolerance '
                    f'{tol[worst]:.3e}; reduce h or check J')
            D = base + s[:, None, None] * eye + Fv[:, :, None] * A[:, None, :]
            Fv = Fv - np.linalg.solve(D, G[:, :, None])[:, :, 0]
            it += 1

    @staticmethod
    def _cayley_increment_batch(Fv):
        """X = F − I = 2 (f^ + f^ f^)/(1 + fᵀf) per row of Fv (N, 3) → (N, 3, 3)."""
        t2 = np.sum(Fv * Fv, axis=1)
        S = Fv[:, :, None] * Fv[:, None, :] - t2[:, None, None] * np.eye(3)
        S[:, 0, 1] -= Fv[:, 2]
        S[:, 0, 2] += Fv[:, 1]
        S[:, 1, 0] += Fv[:, 2]
        S[:, 1, 2] -= Fv[:, 0]
        S[:, 2, 0] -= Fv[:, 1]
        S[:, 2, 1] += Fv[:, 0]
        return (2.0 / (1.0 + t2))[:, None, None] * S

    @staticmethod
    def _rodrigues_increment_batch(Pv):
        """X = exp(p^) − I = a p^ + b p^ p^ per row of Pv (N, 3) → (N, 3, 3)."""
        th2 = np.sum(Pv * Pv, axis=1)
        small = th2 < 1e-12
        safe = np.where(small, 1.0, th2)
        th = np.sqrt(safe)
        a = np.where(small, 1.0 - th2 / 6.0, np.sin(th) / th)
        bb = np.where(small, 0.5 - th2 / 24.0, 2.0 * np.sin(0.5 * th) ** 2 / safe)
        K = np.zeros(Pv.shape + (3,))
        K[:, 0, 1], K[:, 0, 2] = -Pv[:, 2], Pv[:, 1]
        K[:, 1, 0], K[:, 1, 2] = Pv[:, 2], -Pv[:, 0]
        K[:, 2, 0], K[:, 2, 1] = -Pv[:, 1], Pv[:, 0]
        K2 = Pv[:, :, None] * Pv[:, None, :] - th2[:, None, None] * np.eye(3)
        return a[:, None, None] * K + bb[:, None, None] * K2
