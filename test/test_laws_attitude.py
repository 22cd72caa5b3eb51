"""The finite-time attitude law, eq. (27)–(38) (core/laws/attitude.py), in its three forms.

Physics checked:

* eq. (27)/(31)/(34) are what they claim: d/dt⟨K, I − Q⟩ = ωᵀs_K, w = ṡ_K, and
  H(s) w/(sᵀs)^{1−1/p} = ż_K, by finite differences along Q̇ = Qω^;
* the Lyapunov identity V̇_rot = −k_p κ (sᵀs)^{1/p} − (ψᵀLψ)^{1/p} of the proof of
  Theorem 1, by a numerical derivative of V_rot along the error dynamics (13) closed by
  eq. (32), with and without ε, diagonal and full J / L_Ω; the other reading of eq. (32)'s
  ambiguous term, and V_rot without the ½, both break it (NOTES.md item 15);
* the inequality V̇_rot ≤ −κ V_rot^{1/p} on S (eq. 38) with Theorem 1's κ;
* convergence of the continuous closed loop (rigid body + law, RK4) from 1000 seeded
  initial errors including 170°–179.9°, for Ω_d = 0 and a time-varying Ω_d, to Φ < 1e-6;
  V_rot non-increasing along the runs that start in S (eq. 28);
* finite-time convergence: Φ reaches 1e-12 before Theorem 1's settling-time bound and
  each two decades take about half the time of the previous two, while the p = 1 law
  (exponential) takes a constant time per decade (NOTES.md item 12);
* no NaN at s_K = 0 (Q = I, half turns) for ε = 0, ε > 0 and the literal p = 0.75, and the
  torque there is the rigid-body feedforward;
* the discrete-time period-2 chatter of NOTES.md item 16: its amplitude
  (h l^{1/p}/(2 J_min))^{p/(2(p−1))}, its axis (the smallest inertia) and its h² scaling.

The convergence runs integrate 1000 vehicles at once with the law's batch kernel
(:class:`BatchFiniteTimeLaw`), which is tested equal to the reference first; so is the fast
scalar form (:class:`FastFiniteTimeAttitudeController`), from the same (Q, ω) and from a
state and a target — to within first-order round-off bounds derived per case
(test/roundoff.py: the divisors (sᵀs + ε²)^{1−1/p}, (ψᵀL_Ωψ + ε²)^{1−1/p} set them).
"""
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import roundoff
from quad_geometric_control.core.laws.attitude import (
    AttitudeGains, BatchFiniteTimeLaw, FastFiniteTimeAttitudeController,
    FiniteTimeAttitudeController, H_matrix, V_rot, V_rot_dot_predicted, attitude_errors,
    fast_finite_time_torque, finite_time_torque, in_set_S, kappa_theorem1,
    kinematic_rate_command, psi_vec, s_K, w_K, z_K)
from quad_geometric_control.core.plant.lgvi import LGVI
from quad_geometric_control.core.so3 import exp_so3, hat, matrix_from_quat_wxyz, principal_angle
from quad_geometric_control.core.soa import Scratch, principal_angle_soa
from quad_geometric_control.core.types import AttitudeTarget, RigidBodyState

J_DIAG = np.array([0.0820, 0.0845, 0.1377])  # NOTES.md item 1
J = np.diag(J_DIAG)
L_PAPER = np.diag([3.5, 3.5, 3.5])
P_THEOREM = 1.1                               # p ∈ (1, 2) (NOTES.md item 6)
KAPPA_THM = kappa_theorem1(L_PAPER, J, P_THEOREM)


def _rot(rng, n=None):
    return Rotation.random(n, random_state=rng).as_matrix()


def _spd(rng, eig):
    U = _rot(rng)
    return U @ np.diag(eig) @ U.T


# ---------------------------------------------------------------------------------------
# Reference closed loop: the rigid body Ṙ = RΩ^, JΩ̇ = τ − Ω × JΩ and the desired
# attitude Ṙ_d = R_dΩ_d^, with eq. (32) from the law's batch kernel, integrated by a
# hand-written RK4 vectorised over a batch (component-major arrays: vectors (3, N),
# matrices (3, 3, N)). test_batch_kernel_equals_reference checks the kernel against the
# reference form, so the convergence tests are tests of the law.
# ---------------------------------------------------------------------------------------

def _cr(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


def _mtv(M, x):
    return np.einsum('jin,jn->in', M, x)


def _mm(A, B):
    return np.einsum('ijn,jkn->ikn', A, B)


def _hat_b(x):
    z = np.zeros_like(x[0])
    return np.array([[z, -x[2], x[1]], [x[2], z, -x[0]], [-x[1], x[0], z]])


def _s_b(Q, K):
    return np.array([-K[1] * Q[1, 2] + K[2] * Q[2, 1], K[0] * Q[0, 2] - K[2] * Q[2, 0],
                     -K[0] * Q[0, 1] + K[1] * Q[1, 0]])


def _z_b(s, a, eps):
    base = np.sum(s * s, 0) + eps * eps
    pos = base > 0.0
    bs = np.where(pos, base, 1.0)
    return np.where(pos, s / bs ** a, 0.0), pos, bs


def _V_b(Q, om, g):
    s = _s_b(Q, g.K)
    z, _, _ = _z_b(s, g.a, g.eps)
    psi = om + g.kappa * z
    K = np.asarray(g.K)[:, None]
    return (g.k_p * np.sum(K * (1.0 - np.array([Q[0, 0], Q[1, 1], Q[2, 2]])), 0)
            + 0.5 * np.sum(J_DIAG[:, None] * psi * psi, 0))


def _Wd_moving(t):
    """A time-varying desired body rate (rad/s) and its derivative (rad/s²)."""
    return (np.array([0.7 * math.sin(2 * t) + 0.2, 0.8 * math.cos(1.5 * t),
                      0.5 + 0.3 * math.sin(t)]),
            np.array([1.4 * math.cos(2 * t), -1.2 * math.sin(1.5 * t), 0.3 * math.cos(t)]))


def _Wd_zero(_t):
    return np.zeros(3), np.zeros(3)


def _run_batch(R0, Omega0, g, Wd_fun, T, dt, record_every=10):
    """RK4 of the rigid body + eq. (32) + R_d(t) (R_d(0) = I). Returns t, Φ, V (samples ×
    N) and the final R, R_d (3, 3, N)."""
    n = R0.shape[2]
    Jd = J_DIAG[:, None]
    law = BatchFiniteTimeLaw(J, g, Scratch(n))

    def rhs(t, R, W, Rd):
        wd, dwd = Wd_fun(t)
        Wd = np.repeat(wd[:, None], n, 1)
        dWd = np.repeat(dwd[:, None], n, 1)
        Q = np.einsum('jin,jkn->ikn', Rd, R)
        tau = law.torque(Q, W, _mtv(Q, Wd), _mtv(Q, dWd))
        return _mm(R, _hat_b(W)), (tau - _cr(W, Jd * W)) / Jd, _mm(Rd, _hat_b(Wd))

    def record(t, R, W, Rd):
        Q = np.einsum('jin,jkn->ikn', Rd, R)
        wd, _ = Wd_fun(t)
        om = W - _mtv(Q, np.repeat(wd[:, None], n, 1))
        ts.append(t)
        phis.append(principal_angle_soa(Q))
        Vs.append(_V_b(Q, om, g))

    R, W = R0.copy(), Omega0.copy()
    Rd = np.repeat(np.eye(3)[:, :, None], n, 2)
    ts, phis, Vs = [], [], []
    t = 0.0
    record(t, R, W, Rd)
    for k in range(int(round(T / dt))):
        k1 = rhs(t, R, W, Rd)
        k2 = rhs(t + dt / 2, R + dt / 2 * k1[0], W + dt / 2 * k1[1], Rd + dt / 2 * k1[2])
        k3 = rhs(t + dt / 2, R + dt / 2 * k2[0], W + dt / 2 * k2[1], Rd + dt / 2 * k2[2])
        k4 = rhs(t + dt, R + dt * k3[0], W + dt * k3[1], Rd + dt * k3[2])
        R = R + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        W = W + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        Rd = Rd + dt / 6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
        t = (k + 1) * dt
        if (k + 1) % record_every == 0:
            record(t, R, W, Rd)
    return np.array(ts), np.array(phis), np.array(Vs), R, Rd


def _initial_errors(rng):
    """1000 attitude errors: 500 Haar-random, 300 with angle in [170°, 179.9°], 200 in S."""
    haar = _rot(rng, 500)
    ang = rng.uniform(math.radians(170.0), math.radians(179.9), 300)
    ax = rng.normal(size=(300, 3))
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    large = Rotation.from_rotvec(ang[:, None] * ax).as_matrix()
    in_S = []
    while len(in_S) < 200:
        u = rng.normal(size=3)
        Q = exp_so3(rng.uniform(0.05, math.pi / 2) * u / np.linalg.norm(u))
        if in_set_S(Q):
            in_S.append(Q)
    Q0 = np.concatenate([haar, large, np.array(in_S)])
    start_in_S = np.array([in_set_S(Q) for Q in Q0])
    return Q0, start_in_S


# ------------------------------------------------------------------ definitions (27)–(34)
def test_batch_kernel_equals_reference():
    """BatchFiniteTimeLaw equals finite_time_torque vehicle by vehicle, to the round-off
    bound of each (Q, ω) (both forms compute QᵀΩ_d; the kernel gets it from the caller)."""
    rng = np.random.default_rng(10)
    ratios = []
    for g in (AttitudeGains(p=P_THEOREM, kappa=KAPPA_THM),
              AttitudeGains(p=4.0 / 3.0, kappa=0.04, eps=0.05, L_Omega=np.diag([3.0, 4.0, 0.5])),
              AttitudeGains(p=1.9, kappa=2.0), AttitudeGains(p=0.75, kappa=0.04)):
        n = 300
        Q = _rot(rng, n)
        Q[:5] = np.eye(3)                                 # s_K = 0 exactly
        Q[5:40] = [exp_so3(rng.normal(size=3) * 1e-5) for _ in range(35)]
        om = rng.normal(size=(n, 3)) * np.where(np.arange(n) % 3 == 0, 1e-3, 1.0)[:, None]
        om[:3] = 0.0                                      # ψ = 0 exactly
        wd, dwd = rng.normal(size=3), rng.normal(size=3)
        Qs = np.ascontiguousarray(np.transpose(Q, (1, 2, 0)))
        QtWd = _mtv(Qs, np.repeat(wd[:, None], n, 1))
        QtdWd = _mtv(Qs, np.repeat(dwd[:, None], n, 1))
        law = BatchFiniteTimeLaw(J, g, Scratch(n))
        tau = law.torque(Qs, om.T + QtWd, QtWd, QtdWd).copy()
        for i in range(n):
            ref = finite_time_torque(Q[i], om[i], wd, dwd, J, g)
            b = roundoff.torque_bound(Q[i], om[i], Q[i].T @ wd, Q[i].T @ dwd, J, g,
                                      e_omega=2.0 * roundoff.U * (np.linalg.norm(om[i])
                                                                  + np.linalg.norm(wd)),
                                      e_c=3.0 * roundoff.U * np.linalg.norm(wd))
            d = float(np.max(np.abs(tau[:, i] - ref)))
            assert d <= roundoff.tol(b), f'vehicle {i}: {d:.3e} > {roundoff.tol(b):.3e}'
            if math.isfinite(b.e) and b.e > 0.0:
                ratios.append(d / roundoff.tol(b))
    assert 0.0 < max(ratios) <= 1.0


def test_fast_form_equals_reference():
    """FastFiniteTimeAttitudeController / fast_finite_time_torque equal the reference: from
    the same (Q, ω), and from a state and a target (Q, ω recomputed on floats), to the
    round-off bound of each case — which grows without limit where s_K or ψ is within
    round-off of 0 (ε = 0): there one ulp of R moves τ by more than 1e-6 (next test)."""
    rng = np.random.default_rng(20)
    tight = []
    for p in (4.0 / 3.0, 0.75, 1.1, 1.9):
        for eps in (0.0, 0.05):
            gains = AttitudeGains(K=(1.2, 1.1, 1.0), L_Omega=np.diag([10.0, 10.5, 60.0]),
                                  k_p=40.0, kappa=2.0, p=p, eps=eps)
            fast = FastFiniteTimeAttitudeController(J, gains)
            ref_ctl = FiniteTimeAttitudeController(J, gains)
            for k in range(200):
                Q = matrix_from_quat_wxyz(rng.normal(size=4))
                if k % 50 == 0:
                    Q = np.eye(3)                        # s_K = 0 exactly
                elif k % 7 == 0:
                    Q = exp_so3(rng.normal(size=3) * 1e-4)   # near the equilibrium
                omega = rng.normal(size=3) * (1e-3 if k % 5 == 0 else 1.0)
                if k % 50 == 0:
                    omega = np.zeros(3)                  # ψ = 0 exactly
                Wd, dWd = rng.normal(size=3), rng.normal(size=3) * 3.0
                tau = finite_time_torque(Q, omega, Wd, dWd, J, gains)
                b = roundoff.torque_bound(Q, omega, Q.T @ Wd, Q.T @ dWd, J, gains)
                got = fast_finite_time_torque(Q, omega, Wd, dWd, J, gains)
                assert np.max(np.abs(got - tau)) <= roundoff.tol(b), (p, eps, k)
                # from a state and a target
                R_d = matrix_from_quat_wxyz(rng.normal(size=4))
                st = RigidBodyState(R=R_d @ Q, b=np.zeros(3), v=np.zeros(3),
                                    Omega=omega + Q.T @ Wd)
                tg = AttitudeTarget(R_d=R_d, Omega_d=Wd, dOmega_d=dWd, phi_c=np.zeros(3), f=40.0)
                Qs, oms = attitude_errors(st.R, st.Omega, R_d, Wd)
                b = roundoff.torque_bound(Qs, oms, Qs.T @ Wd, Qs.T @ dWd, J, gains,
                                          **roundoff.state_error_inputs(oms, Wd))
                d = float(np.max(np.abs(fast.update(st, tg) - ref_ctl.update(st, tg))))
                assert d <= roundoff.tol(b), (p, eps, k, d, roundoff.tol(b))
                tight.append(roundoff.tol(b) < 1e-9 * max(1.0, float(np.max(np.abs(tau)))))
    # the bound is small (relative 1e-9) in most cases: the comparison means something
    assert np.mean(tight) > 0.8


def test_attitude_law_is_ill_conditioned_at_the_equilibrium():
    """Why the bounds above grow without limit at s_K ≈ 0: there the reference itself
    moves by far more than 1e-12 when R changes by one ulp (p near 2, ε = 0: z_K takes
    the direction of the rounding error), so no other rounding can be expected to agree."""
    gains = AttitudeGains(p=1.9, eps=0.0)
    ctl = FiniteTimeAttitudeController(J, gains)
    R_d = matrix_from_quat_wxyz([1.0, 0.2, -0.3, 0.1])
    tg = AttitudeTarget(R_d=R_d, Omega_d=np.zeros(3), dOmega_d=np.zeros(3),
                        phi_c=np.zeros(3), f=40.0)
    st = RigidBodyState(R=R_d.copy(), b=np.zeros(3), v=np.zeros(3), Omega=np.zeros(3))
    R1 = R_d.copy()
    R1[0, 1] = np.nextafter(R1[0, 1], 1.0)
    st1 = RigidBodyState(R=R1, b=st.b, v=st.v, Omega=st.Omega)
    moved = np.max(np.abs(ctl.update(st1, tg) - ctl.update(st, tg)))
    assert moved > 1e-6


@pytest.mark.filterwarnings('ignore::RuntimeWarning')
def test_fast_form_names_the_non_finite_field():
    gains = AttitudeGains()
    fast = FastFiniteTimeAttitudeController(J, gains)
    ref_ctl = FiniteTimeAttitudeController(J, gains)
    st = RigidBodyState(R=np.eye(3), b=np.zeros(3), v=np.zeros(3), Omega=np.ones(3))
    tg = AttitudeTarget(R_d=np.eye(3), Omega_d=np.zeros(3), dOmega_d=np.zeros(3),
                        phi_c=np.zeros(3), f=40.0)
    bad = np.array([0.0, np.nan, 0.0])
    for s, t, field in ((RigidBodyState(R=st.R, b=st.b, v=st.v, Omega=bad), tg, 'state.Omega'),
                        (st, AttitudeTarget(R_d=tg.R_d, Omega_d=bad, dOmega_d=tg.dOmega_d,
                                            phi_c=tg.phi_c, f=tg.f), 'target.Omega_d'),
                        (st, AttitudeTarget(R_d=tg.R_d, Omega_d=tg.Omega_d, dOmega_d=bad,
                                            phi_c=tg.phi_c, f=tg.f), 'target.dOmega_d')):
        with pytest.raises(ValueError) as expected:
            ref_ctl.update(s, t)
        with pytest.raises(ValueError) as got:
            fast.update(s, t)
        assert str(got.value) == str(expected.value) and field in str(got.value)


def test_fast_and_batch_forms_take_diagonal_J_and_L_only():
    full = AttitudeGains(L_Omega=((3.5, 0.1, 0.0), (0.1, 3.5, 0.0), (0.0, 0.0, 3.5)))
    FiniteTimeAttitudeController(J, full)             # the reference takes any
    with pytest.raises(ValueError, match='L_Omega must be a diagonal'):
        FastFiniteTimeAttitudeController(J, full)
    with pytest.raises(ValueError, match='J must be a diagonal'):
        BatchFiniteTimeLaw(J + 0.001, AttitudeGains(), Scratch(2))


def test_batch_lyapunov_function_equals_V_rot():
    """_V_b (eq. 36 on the batch layout, used by the convergence runs) is V_rot: ~10
    products and sums of terms ≤ k_p Σk_i · 2 + ½ J_max ‖ψ‖², each form within 12 u of
    that size."""
    rng = np.random.default_rng(13)
    g = AttitudeGains(p=P_THEOREM, kappa=KAPPA_THM)
    Q = _rot(rng, 200)
    om = rng.normal(size=(200, 3))
    Vb = _V_b(np.ascontiguousarray(np.transpose(Q, (1, 2, 0))), om.T, g)
    for i in range(200):
        V = V_rot(Q[i], om[i], J, g)
        psi = psi_vec(om[i], z_K(s_K(Q[i], g.K), g.a, g.eps), g.kappa)
        size = g.k_p * 2.0 * sum(g.K) + 0.5 * J_DIAG.max() * float(psi @ psi)
        # ψ = ω + κ z_K carries the z_K error of the law: ≤ κ·2(2 + a)·4u·Σk/|s|^{2a}
        s = float(np.linalg.norm(s_K(Q[i], g.K)))
        e_psi = g.kappa * 8.0 * 4.0 * roundoff.U * sum(g.K) / max(s, 1e-300) ** (2 * g.a)
        tol = roundoff.SAFETY * 2.0 * (12.0 * roundoff.U * size
                                       + J_DIAG.max() * np.linalg.norm(psi) * e_psi)
        assert abs(Vb[i] - V) <= tol, i


def test_kappa_theorem1_definition():
    k = kappa_theorem1(L_PAPER, J, P_THEOREM)
    assert k ** P_THEOREM == pytest.approx(3.5 / 0.1377, rel=1e-12)
    assert k == pytest.approx(18.94, abs=0.01)  # NOTES.md item 12: "≈ 19"
    assert kappa_theorem1(L_PAPER, J, 4.0 / 3.0) == pytest.approx((3.5 / 0.1377) ** 0.75)


def test_sK_w_and_H_are_the_derivatives_they_claim():
    """d/dt⟨K, I − Q⟩ = ωᵀs_K (27), ṡ_K = w (31), ż_K = H w/(sᵀs + ε²)^{1−1/p} (34),
    by central differences along Q(t) = Q exp(tω^)."""
    rng = np.random.default_rng(11)
    K = (1.2, 1.1, 1.0)
    Kd = np.diag(K)
    d = 1e-6
    for _ in range(100):
        Q, om = _rot(rng), rng.normal(size=3)
        Qp, Qm = Q @ exp_so3(d * om), Q @ exp_so3(-d * om)
        morse = (np.trace(Kd - Kd @ Qp) - np.trace(Kd - Kd @ Qm)) / (2 * d)
        assert morse == pytest.approx(om @ s_K(Q, K), rel=1e-7, abs=1e-9)
        np.testing.assert_allclose((s_K(Qp, K) - s_K(Qm, K)) / (2 * d), w_K(Q, om, K),
                                   rtol=1e-7, atol=1e-8)
        for p, eps in ((1.1, 0.0), (4.0 / 3.0, 0.0), (1.5, 0.2), (0.75, 0.0)):
            a = 1.0 - 1.0 / p
            s = s_K(Q, K)
            dz = (z_K(s_K(Qp, K), a, eps) - z_K(s_K(Qm, K), a, eps)) / (2 * d)
            pred = H_matrix(s, a, eps) @ w_K(Q, om, K) / (s @ s + eps * eps) ** a
            np.testing.assert_allclose(dz, pred, rtol=1e-6, atol=1e-7)


def test_kinematic_stage_decreases_morse_function_as_eq35():
    """With ω = −κ z_K (proof of Theorem 1): d/dt⟨K, I − Q⟩ = −κ (s_Kᵀs_K)^{1/p} (eq. 35)."""
    rng = np.random.default_rng(12)
    g = AttitudeGains(p=P_THEOREM, kappa=3.0)
    for _ in range(50):
        Q, Wd = _rot(rng), rng.normal(size=3)
        om = kinematic_rate_command(Q, Wd, g) - Q.T @ Wd   # the error rate it commands
        s = s_K(Q, g.K)
        assert om @ s == pytest.approx(-g.kappa * (s @ s) ** (1.0 / g.p), rel=1e-12)


# ---------------------------------------------------------------- Lyapunov identity
def _error_dynamics_rhs(J_, Wd_fun, law, g):
    """Eq. (13): Jω̇ = τ + J(ω × QᵀΩ_d − QᵀΩ̇_d) − (ω + QᵀΩ_d) × J(ω + QᵀΩ_d), Q̇ = Qω^."""
    Jinv = np.linalg.inv(J_)

    def f(t, Q, om):
        Wd, dWd = Wd_fun(t)
        tau = law(Q, om, Wd, dWd, J_, g)
        u = om + Q.T @ Wd
        dom = Jinv @ (tau + J_ @ (np.cross(om, Q.T @ Wd) - Q.T @ dWd) - np.cross(u, J_ @ u))
        return Q @ hat(om), dom
    return f


def _rk4(f, t, Q, om, dt):
    k1 = f(t, Q, om)
    k2 = f(t + dt / 2, Q + dt / 2 * k1[0], om + dt / 2 * k1[1])
    k3 = f(t + dt / 2, Q + dt / 2 * k2[0], om + dt / 2 * k2[1])
    k4 = f(t + dt, Q + dt * k3[0], om + dt * k3[1])
    return (Q + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0]),
            om + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1]))


def _numerical_Vdot(f, t, Q, om, V):
    """dV/dt along the flow of f at (t, Q, ω): central differences of one RK4 step forward
    and back, Richardson-extrapolated over two steps (error ~1e-12 relative here)."""
    vals = []
    for d in (1e-4, 5e-5):
        Qp, op = _rk4(f, t, Q, om, d)
        Qm, omm = _rk4(f, t, Q, om, -d)
        vals.append((V(Qp, op) - V(Qm, omm)) / (2 * d))
    return (4 * vals[1] - vals[0]) / 3


def _other_reading(Q, om, Wd, dWd, J_, g):
    """Eq. (32) with κ J((ω + QᵀΩ_d) × z_K) instead of κ (J(ω + QᵀΩ_d)) × z_K."""
    tau = finite_time_torque(Q, om, Wd, dWd, J_, g)
    z = z_K(s_K(Q, g.K), g.a, g.eps)
    u = om + Q.T @ Wd
    return tau - g.kappa * np.cross(J_ @ u, z) + g.kappa * (J_ @ np.cross(u, z))


@pytest.mark.parametrize('p', [1.1, 4.0 / 3.0, 1.7])
@pytest.mark.parametrize('eps', [0.0, 0.05])
@pytest.mark.parametrize('full', [False, True], ids=['diagonal', 'full'])
def test_Vrot_dot_identity_along_error_dynamics(p, eps, full):
    rng = np.random.default_rng(int(100 * p) + int(1000 * eps) + full)
    J_ = _spd(rng, [0.07, 0.09, 0.14]) if full else J
    L = _spd(rng, [2.0, 3.5, 5.0]) if full else L_PAPER
    g = AttitudeGains(p=p, kappa=2.0, eps=eps, L_Omega=L)
    f = _error_dynamics_rhs(J_, _Wd_moving, finite_time_torque, g)
    for _ in range(25):
        Q, om, t = _rot(rng), rng.normal(size=3), rng.uniform(0.0, 3.0)
        num = _numerical_Vdot(f, t, Q, om, lambda Q_, o_: V_rot(Q_, o_, J_, g))
        pred = V_rot_dot_predicted(Q, om, g)
        assert pred < 0.0
        assert num == pytest.approx(pred, rel=1e-6)


def test_other_reading_of_eq32_and_V_without_half_break_the_identity():
    """NOTES.md item 15: only κ (J(ω + QᵀΩ_d)) × z_K with ½ ψᵀJψ gives the identity."""
    rng = np.random.default_rng(15)
    g = AttitudeGains(p=4.0 / 3.0, kappa=10.0)
    f_other = _error_dynamics_rhs(J, _Wd_moving, _other_reading, g)
    f_ours = _error_dynamics_rhs(J, _Wd_moving, finite_time_torque, g)
    rel_other, rel_nohalf = [], []
    for _ in range(30):
        Q, om, t = _rot(rng), rng.normal(size=3), rng.uniform(0.0, 3.0)
        pred = V_rot_dot_predicted(Q, om, g)
        num = _numerical_Vdot(f_other, t, Q, om, lambda Q_, o_: V_rot(Q_, o_, J, g))
        rel_other.append(abs(num / pred - 1.0))

        def V_eq36_as_printed(Q_, o_):
            psi = psi_vec(o_, z_K(s_K(Q_, g.K), g.a, g.eps), g.kappa)
            return V_rot(Q_, o_, J, g) + 0.5 * psi @ J @ psi
        num = _numerical_Vdot(f_ours, t, Q, om, V_eq36_as_printed)
        rel_nohalf.append(abs(num / pred - 1.0))
    assert np.median(rel_other) > 1e-3 and max(rel_other) > 3e-2   # vs 1e-6 for ours
    assert np.median(rel_nohalf) > 1e-1


def test_Vrot_dot_bound_of_eq38_on_S():
    """With Theorem 1's κ and k_p > 1: V̇_rot ≤ −κ V_rot^{1/p} for Q ∈ S (eq. 38)."""
    rng = np.random.default_rng(16)
    g = AttitudeGains(p=P_THEOREM, kappa=KAPPA_THM)
    n = 0
    while n < 500:
        Q = exp_so3(rng.normal(size=3) * rng.uniform(0.01, 1.0))
        if not in_set_S(Q):
            continue
        n += 1
        om = rng.normal(size=3) * 10.0 ** rng.uniform(-3, 1)
        V = V_rot(Q, om, J, g)
        assert V_rot_dot_predicted(Q, om, g) <= -g.kappa * V ** (1.0 / g.p) * (1 - 1e-12)


# ---------------------------------------------------------------- convergence, 1000 runs
@pytest.fixture(scope='module', params=['Omega_d=0', 'Omega_d(t)'])
def batch_runs(request):
    rng = np.random.default_rng(2018)
    Q0, start_in_S = _initial_errors(rng)
    R0 = np.ascontiguousarray(np.transpose(Q0, (1, 2, 0)))   # R_d(0) = I, so R(0) = Q(0)
    Wd_fun = _Wd_zero if request.param == 'Omega_d=0' else _Wd_moving
    Omega0 = np.zeros((3, Q0.shape[0]))                      # at rest: ω(0) = −QᵀΩ_d(0)
    g = AttitudeGains(p=P_THEOREM, kappa=KAPPA_THM)
    ts, phis, Vs, R, Rd = _run_batch(R0, Omega0, g, Wd_fun, T=0.6, dt=1e-3)
    return dict(Q0=Q0, start_in_S=start_in_S, ts=ts, phis=phis, Vs=Vs, R=R, Rd=Rd)


@pytest.mark.slow   # long closed-loop runs
def test_converges_from_1000_initial_errors(batch_runs):
    r = batch_runs
    phi0 = np.array([principal_angle(Q) for Q in r['Q0']])
    assert r['Q0'].shape[0] >= 1000
    assert np.sum(phi0 > math.radians(170.0)) >= 300 and phi0.max() > math.radians(179.8)
    # the integrator kept R, R_d on SO(3) well below the accuracy asked of Φ
    for M in (r['R'], r['Rd']):
        assert np.max(np.abs(np.einsum('jin,jkn->ikn', M, M) - np.eye(3)[:, :, None])) < 1e-6
    final = r['phis'][-1]
    assert np.all(final < 1e-6), f'{np.sum(final >= 1e-6)} runs did not reach 1e-6 rad'
    # and they got there early: every run is below 1e-6 rad by t = 0.5 s
    assert np.all(r['phis'][r['ts'] >= 0.5] < 1e-6)


def test_Vrot_non_increasing_from_S(batch_runs):
    r = batch_runs
    V = r['Vs'][:, r['start_in_S']]
    assert V.shape[1] >= 200
    dV = np.diff(V, axis=0)
    assert np.all(dV <= 1e-12 * V[0]), f'max increase {dV.max():.3e}'
    assert np.all(V[-1] < 1e-12 * V[0])


# ------------------------------------------------------------------ finite time
@pytest.mark.slow   # long closed-loop runs
def test_finite_time_versus_exponential():
    """p = 1.1: Φ reaches 1e-12 before Theorem 1's bound T ≤ V₀^{1−1/p}/(κ(1−1/p)) and each
    two decades take about half as long as the two before (log Φ bends down); p = 1
    (the same law without fractional powers, exponential): a constant time per decade."""
    Q0 = exp_so3([0.3, -0.2, 0.25])
    assert in_set_S(Q0)
    R0 = Q0[:, :, None].copy()

    def decade_times(g, T, dt):
        ts, phis, Vs, _, _ = _run_batch(R0, np.zeros((3, 1)), g, _Wd_zero, T, dt,
                                        record_every=1)
        phis = phis[:, 0]

        def t_below(x):
            i = int(np.argmax(phis < x))
            assert phis[i] < x, f'Φ never went below {x}'
            return ts[i]
        return t_below, Vs[:, 0], ts

    g_ft = AttitudeGains(p=P_THEOREM, kappa=KAPPA_THM)
    # small step: near Φ ~ 1e-12 the law's gain |s|^{−2(1−1/p)} is large (stiff)
    t_ft, V_ft, ts = decade_times(g_ft, 0.4, 2.5e-4)
    T_bound = V_ft[0] ** g_ft.a / (g_ft.kappa * g_ft.a)
    assert t_ft(1e-12) < T_bound
    d = [t_ft(10.0 ** -e) for e in (3, 5, 7, 9, 11)]
    spans = np.diff(d)           # time for each two decades
    print(f'p = 1.1: T_bound = {T_bound:.3f} s, Φ < 1e-12 at {t_ft(1e-12):.4f} s, '
          f'two-decade times {np.round(spans, 4)}')
    assert np.all(spans[1:] / spans[:-1] < 0.7), spans
    assert spans[-1] < 0.3 * spans[0]

    g_exp = AttitudeGains(p=1.0, kappa=kappa_theorem1(L_PAPER, J, 1.0))
    t_exp, _, _ = decade_times(g_exp, 0.6, 1e-3)
    d = [t_exp(10.0 ** -e) for e in (3, 5, 7)]
    spans = np.diff(d)
    print(f'p = 1: two-decade times {np.round(spans, 4)}')
    assert spans[1] / spans[0] == pytest.approx(1.0, abs=0.1)
    assert t_exp(1e-7) > t_ft(1e-12)


# ------------------------------------------------------------ s_K = 0, no NaN
@pytest.mark.parametrize('p, eps', [(4.0 / 3.0, 0.0), (4.0 / 3.0, 0.01), (1.1, 0.0),
                                    (0.75, 0.0), (0.75, 0.01)])
def test_no_nan_at_sK_zero(p, eps):
    g = AttitudeGains(p=p, kappa=0.04 if p < 1 else 5.0, eps=eps)
    rng = np.random.default_rng(17)
    Wd, dWd = rng.normal(size=3), rng.normal(size=3)
    # Q = I, ω = 0: perfect tracking; τ is the rigid-body feedforward J Ω̇_d + Ω_d × JΩ_d
    tau = finite_time_torque(np.eye(3), np.zeros(3), Wd, dWd, J, g)
    np.testing.assert_allclose(tau, J @ dWd + np.cross(Wd, J @ Wd), rtol=1e-14, atol=1e-15)
    assert finite_time_torque(np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), J,
                              g).tolist() == [0.0, 0.0, 0.0]
    assert V_rot(np.eye(3), np.zeros(3), J, g) == 0.0
    assert V_rot_dot_predicted(np.eye(3), np.zeros(3), g) == 0.0
    # the other zeros of s_K: half turns about the principal axes of K (unstable)
    for ax in np.eye(3):
        Q = np.diag(2 * ax - 1.0)
        assert np.all(s_K(Q, g.K) == 0.0)
        for om in (np.zeros(3), rng.normal(size=3)):
            tau = finite_time_torque(Q, om, Wd, dWd, J, g)
            assert np.all(np.isfinite(tau))
            assert np.isfinite(V_rot(Q, om, J, g))
    # through the controller object, with a RigidBodyState
    ctl = FiniteTimeAttitudeController(J, g)
    st = RigidBodyState(R=np.eye(3), b=np.zeros(3), v=np.zeros(3), Omega=np.zeros(3))
    tg = AttitudeTarget(R_d=np.eye(3), Omega_d=np.zeros(3), dOmega_d=np.zeros(3),
                        phi_c=np.zeros(3), f=0.0)
    assert ctl.update(st, tg).tolist() == [0.0, 0.0, 0.0]


def test_torque_continuous_approaching_sK_zero():
    """ε = 0, p ∈ (1, 2): the torque tends to 0 as Q → I with ω = −κ z_K (on the sliding
    surface ψ = 0, where the singular derivative term is bounded: it is −κ d/dt z_K)."""
    g = AttitudeGains(p=P_THEOREM, kappa=KAPPA_THM)
    taus = []
    for th in (1e-2, 1e-4, 1e-6, 1e-8):
        Q = exp_so3(th * np.array([0.6, -0.48, 0.64]))
        om = -g.kappa * z_K(s_K(Q, g.K), g.a, g.eps)
        taus.append(np.linalg.norm(finite_time_torque(Q, om, np.zeros(3), np.zeros(3), J, g)))
    assert np.all(np.isfinite(taus)) and np.all(np.diff(taus) < 0.0)
    assert taus[-1] < 1e-3 * taus[0]


# ------------------------------------------------------------ discrete-time chatter
def _sampled_hover(h, g, T=8.0):
    """The sampled loop: torque held over each step h, rigid body by the LGVI (implicit)."""
    ctl = FiniteTimeAttitudeController(J, g)
    plant = LGVI(4.34, J, h, g=0.0, method='implicit')
    st = RigidBodyState(R=exp_so3([0.2, -0.25, 0.15]), b=np.zeros(3), v=np.zeros(3),
                        Omega=np.zeros(3))
    tg = AttitudeTarget(R_d=np.eye(3), Omega_d=np.zeros(3), dOmega_d=np.zeros(3),
                        phi_c=np.zeros(3), f=0.0)
    psis = []
    for _ in range(int(round(T / h))):
        tau = ctl.update(st, tg)
        Q, om = attitude_errors(st.R, st.Omega, tg.R_d, tg.Omega_d)
        psis.append(psi_vec(om, z_K(s_K(Q, g.K), g.a, g.eps), g.kappa))
        st = plant.step(st, 0.0, tau)
    return np.array(psis)


def test_discrete_chatter_amplitude_formula():
    """NOTES.md item 16: period-2 oscillation of ψ about the axis of smallest inertia, of
    size (h l^{1/p}/(2 J_min))^{p/(2(p−1))}; measured within 10 % of it at the paper's
    gains (κ = 0.04, p = 4/3, l = 3.5), and shrinking like h^{p/(2(p−1))} = h²."""
    g = AttitudeGains(p=4.0 / 3.0, kappa=0.04)
    l = 3.5
    amps = {}
    for h in (0.01, 0.005):
        psis = _sampled_hover(h, g)
        last = psis[-int(round(1.0 / h)):]
        pred = (h * l ** (1.0 / g.p) / (2.0 * J_DIAG.min())) ** (g.p / (2.0 * (g.p - 1.0)))
        amp = np.max(np.abs(last), axis=0)
        assert int(np.argmax(amp)) == int(np.argmin(J_DIAG))         # the roll axis
        assert amp[0] == pytest.approx(pred, rel=0.1)
        assert amp[1] < 1e-3 * amp[0] and amp[2] < 1e-3 * amp[0]
        # period 2: ψ_{k+1} = −ψ_k
        assert np.max(np.abs(last[1:] + last[:-1])) < 1e-3 * amp[0]
        amps[h] = amp[0]
    assert amps[0.01] / amps[0.005] == pytest.approx(4.0, rel=0.05)
