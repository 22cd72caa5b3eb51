"""The Lee–Leok–McClamroch baseline (core/laws/lee.py): reference form and batch kernel.

* e_R and e_Ω against scipy's rotation vector (|e_R| = sin Φ about the error axis);
* zero tracking error gives exactly the feed-forward torque Ω × JΩ + J Ω̇_d;
* the law flies the paper's helix through the ordinary closed loop (build_stages accepts it);
* the batch kernel (:class:`BatchLeeLaw`, shared and per-vehicle gains) equals the
  reference to the round-off bound of each case (test/roundoff.py).
"""
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import roundoff
from quad_geometric_control.core.closed_loop import build_stages, run_closed_loop
from quad_geometric_control.core.laws.attitude import attitude_errors_soa
from quad_geometric_control.core.laws.lee import (
    LEE_NOMINAL, BatchLeeLaw, LeeAttitudeController, LeeGains, lee_errors, lee_torque)
from quad_geometric_control.core.params import load_scenario
from quad_geometric_control.core.so3 import cross, exp_so3
from quad_geometric_control.core.soa import Scratch
from quad_geometric_control.core.types import AttitudeTarget, RigidBodyState

CONFIG = Path(__file__).resolve().parents[1] / 'config'
J = np.diag([0.0820, 0.0845, 0.1377])


def test_lee_errors_against_scipy_rotation_vector():
    rng = np.random.default_rng(4)
    for _ in range(50):
        R_d = Rotation.random(random_state=rng).as_matrix()
        R = Rotation.random(random_state=rng).as_matrix()
        W, W_d = rng.normal(size=3), rng.normal(size=3)
        e_R, e_W, Q, _ = lee_errors(R, W, R_d, W_d)
        rv = Rotation.from_matrix(R_d.T @ R).as_rotvec()
        phi = np.linalg.norm(rv)
        assert np.allclose(e_R, math.sin(phi) * rv / phi, atol=1e-12)
        assert np.allclose(e_W, W - (R_d.T @ R).T @ W_d, atol=1e-12)


def test_zero_error_gives_exact_feedforward_torque():
    rng = np.random.default_rng(5)
    R = exp_so3(rng.normal(size=3))
    W, dW = rng.normal(size=3), rng.normal(size=3)
    tau = lee_torque(R, W, R, W, dW, J, LEE_NOMINAL)
    assert np.allclose(tau, cross(W, J @ W) + J @ dW, atol=1e-13)


def test_lee_gains_are_validated():
    with pytest.raises(ValueError, match='k_R'):
        LeeGains(k_R=-1.0)
    with pytest.raises(ValueError, match='k_Omega'):
        LeeGains(k_Omega=(1.0, float('nan'), 1.0))


def test_lee_controller_names_bad_input():
    ctl = LeeAttitudeController(J)
    st = RigidBodyState(R=np.eye(3), b=np.zeros(3), v=np.zeros(3), Omega=np.zeros(3))
    tgt = AttitudeTarget(R_d=np.eye(3), Omega_d=np.array([np.nan, 0, 0]),
                         dOmega_d=np.zeros(3), phi_c=np.zeros(3), f=40.0)
    with pytest.raises(ValueError, match='Omega_d'):
        ctl.update(st, tgt)


def test_lee_law_converges_on_the_paper_helix():
    """config/helix_tuned.yaml (paper's helix, start 1 m off, h = 1 ms) with the Lee law
    at Lee et al.'s gains: measured 1.15 mm RMS, Φ < 0.1° from 1.42 s, < 0.075° after 2 s."""
    sc = load_scenario(CONFIG / 'helix_tuned.yaml')
    stages = build_stages(sc, attitude=LeeAttitudeController(sc.vehicle.J, LEE_NOMINAL))
    log, m = run_closed_loop(sc, stages=stages)
    assert m['rms_position_error_m'] < 2e-3
    assert m['final_position_error_m'] < 2e-3
    assert m['t_attitude_0p1deg_s'] is not None and m['t_attitude_0p1deg_s'] < 2.0
    assert np.degrees(log['Phi'][log['t'] >= 2.0].max()) < 0.1
    # and not by accident: the initial error is large
    assert log['pos_err'][0, 0] == pytest.approx(1.0)


@pytest.mark.parametrize('per_vehicle', [False, True])
def test_batch_kernel_equals_reference(per_vehicle):
    """BatchLeeLaw from states and targets (Q, QᵀΩ_d, QᵀΩ̇_d by attitude_errors_soa) equals
    lee_torque vehicle by vehicle: the forms compute Q and its products differently (3-term
    dots), so the bound carries e_Q = 3u and e_c = 6u‖Ω_d‖."""
    rng = np.random.default_rng(8)
    n = 200
    R = np.array([exp_so3(rng.normal(size=3) * 2.0) for _ in range(n)])
    R_d = np.array([exp_so3(rng.normal(size=3) * 2.0) for _ in range(n)])
    W, W_d, dW_d = (rng.normal(size=(n, 3)) * s for s in (2.0, 1.0, 3.0))
    if per_vehicle:
        scales = np.geomspace(0.1, 10.0, n)
        kR0, kW0 = LEE_NOMINAL.diag()
        gains = (kR0[:, None] * scales, kW0[:, None] * np.sqrt(scales))
    else:
        gains = LEE_NOMINAL
    soa = lambda x: np.ascontiguousarray(np.moveaxis(x, 0, -1))  # noqa: E731
    ws = Scratch(n)
    Q, QtWd, QtdWd = attitude_errors_soa(soa(R), soa(R_d), soa(W_d), soa(dW_d), ws)
    tau = BatchLeeLaw(J, gains, n, ws).torque(Q, soa(W), QtWd, QtdWd)
    for i in range(n):
        g = LeeGains(tuple(gains[0][:, i]), tuple(gains[1][:, i])) if per_vehicle else gains
        ref = lee_torque(R[i], W[i], R_d[i], W_d[i], dW_d[i], J, g)
        Qi = R_d[i].T @ R[i]
        kR, kW = g.diag()
        b = roundoff.lee_bound(Qi, W[i], Qi.T @ W_d[i], Qi.T @ dW_d[i], J, kR, kW,
                               e_Q=3.0 * roundoff.U,
                               e_c=6.0 * roundoff.U * np.linalg.norm(W_d[i]))
        assert np.max(np.abs(tau[:, i] - ref)) <= roundoff.tol(b), i


def test_batch_kernel_takes_diagonal_J_only():
    with pytest.raises(ValueError, match='BatchLeeLaw: J must be a diagonal'):
        BatchLeeLaw(J + 0.001, LEE_NOMINAL, 3)
