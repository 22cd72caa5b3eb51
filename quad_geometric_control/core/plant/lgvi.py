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

Everything here is pure numpy / Python floats; no ROS imports. Two forms of one step
stand side by side in :class:`LGVI`: :meth:`LGVI.step`, one vehicle in scalar arithmetic
(numpy's generic routines cost several µs per call on 3-vectors, STYLE.md habit 7), and
:meth:`LGVI.step_batch`, N vehicles in structure-of-arrays layout — the kernel the batch
fleet runs (core/plant/vehicle.py ``BatchPlant``) — tested against the scalar step.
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
        # Python floats: the scalar kernels' arithmetic on numpy scalars costs ~5x more
        # (the same IEEE operations, so the same bits)
        self._j = tuple(float(J[i, j]) for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)))
        self._2j = tuple(2.0 * x for x in self._j)
        self._ldl = _ldl_constants(J)
        # (3, 1) column of a diagonal J for the batch kernel, None otherwise
        self._jdiag = (np.diag(J).copy()[:, None]
                       if J[0, 1] == 0.0 and J[0, 2] == 0.0 and J[1, 2] == 0.0 else None)
        self._implicit = method == 'implicit'
        #: Newton updates used by the last implicit step (for :meth:`step_batch` the
        #: common count until every vehicle converged); 0 for the explicit method.
        self.last_newton_iterations = 0

    def __repr__(self) -> str:
        return (f'LGVI(mass={self.mass}, J={self.J.tolist()}, h={self.h}, g={self.g}, '
                f'method={self.method!r})')

    def step(self, state: RigidBodyState, f, tau, force_ext_ned=None,
             torque_ext_frd=None, t_next: float | None = None) -> RigidBodyState:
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
        t_next : time stamp of the result, s (default ``state.t + h``; a caller that counts
            steps passes (k + 1) h, which accumulates no round-off).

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
            t=state.t + h if t_next is None else t_next,
        )

    def step_batch(self, R, b, v, W, f, tau, ws, out, force_ext_ned=None,
                   torque_ext_frd=None):
        """Eq. (45) for N vehicles at once — the batch fleet's kernel (:meth:`step`'s twin).

        Structure of arrays: R (3, 3, N) body FRD → NED; b (3, N) NED m; v (3, N) inertial
        NED m/s; W (3, N) body FRD rad/s; f (N,) thrust along −b3, N; tau (3, N) body FRD
        N·m; force_ext_ned (3,) or (3, N) N, torque_ext_frd (3,) or (3, N) N·m, optional,
        as in :meth:`step`. ``ws``: the caller's work arrays — an object whose ``s(name)``,
        ``v(name)``, ``m(name)`` return a reused (N,), (3, N), (3, 3, N) float64 buffer
        (core/soa.py ``Scratch``, 64-byte aligned); ``out``: (R, b, v, W) arrays of the
        input shapes the new state is written to (they must not alias the inputs).

        Returns a (N,) bool mask of the vehicles whose implicit Newton solve did not
        converge within ``newton_max_iter`` (their new state is not meaningful); the
        iteration runs until every vehicle has converged, the ones that have stay put, and
        :attr:`last_newton_iterations` is that common count.

        The operations are those of :meth:`step`, component by component, in ``ws`` with
        ``out=``. The implicit solve is written for a diagonal J — every scenario's
        (``vehicle.inertia_diag``), so the zero products are left out; a full J is the
        scalar step's (ValueError here). The explicit F_k takes any J. The sums are formed
        in another order in places (einsum's R X, gravity after the thrust term), so the
        result agrees with :meth:`step` to round-off rather than bit for bit (tested).
        """
        h, m = self.h, self.mass
        mul, add, sub = np.multiply, np.add, np.subtract
        n = W.shape[1]
        Rn, bn, vn, Wn = out
        diag = self._jdiag is not None
        if self._implicit and not diag:
            raise ValueError('LGVI.step_batch: the implicit solve needs a diagonal J '
                             f'(vehicle.inertia_diag), got {self.J.tolist()}; use step()')
        p = mul(self._jdiag, W, out=ws.v('p')) if diag else self.J @ W
        if torque_ext_frd is not None:
            tau = add(tau, np.reshape(torque_ext_frd, (3, -1)), out=ws.v('tau_ext'))
        failed = np.zeros(n, dtype=bool)
        X = ws.m('X')
        if self._implicit:
            # G and its Jacobian without the zero products; the nine products f_i a_j of
            # the residual are the ones the Jacobian needs (f_i a_j = a_j f_i)
            m00, _, _, m11, _, m22 = self._2j
            A = mul(h, p, out=ws.v('a'))
            a0, a1, a2 = A
            F, Fn = ws.v('f'), ws.v('fn')
            mul(0.5 * h, W, out=F)
            t, u = ws.s('t'), ws.s('u')
            tol = np.abs(a0, out=ws.s('tol'))
            np.maximum(tol, np.abs(a1, out=t), out=tol)
            np.maximum(tol, np.abs(a2, out=t), out=tol)
            tol *= self.newton_tol
            active = np.ones(n, dtype=bool)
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
                if it >= self.newton_max_iter:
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
        else:
            # the paper's F_k = exp(hΩ^): _rodrigues_increment, component-wise
            self.last_newton_iterations = 0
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
        # R_{k+1} = R + R X; v_{k+1} = v − (h f/m) R_{k+1} e3 + h g e3 (+ h F_ext/m);
        # b_{k+1} = b + h v
        add(R, np.einsum('ikn,kjn->ijn', R, X, out=ws.m('RX')), out=Rn)
        t = ws.s('t')
        mul(h, f, out=t)
        t /= m
        sub(v, mul(t, Rn[:, 2], out=vn), out=vn)
        vn[2] += h * self.g
        if force_ext_ned is not None:
            vn += (h / m) * np.reshape(force_ext_ned, (3, -1))
        mul(h, v, out=bn)
        add(b, bn, out=bn)
        # Π_{k+1} = p + (Xᵀp + h τ), then Ω_{k+1} = J⁻¹Π by the elimination constants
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
        return failed
