"""Tests of the SO(3) helpers (core/so3.py).

Checked against independent references: numpy's ``np.cross`` for hat/cross, scipy's
``Rotation`` for exp/log and both quaternion orders on 5000 seeded random rotations plus
the edge cases (identity, half turns about each axis, angles within 1e-6 of π and down to
1e-13); the exp/log round trip in both directions; the attitude-error angle Φ for tiny
angles where the paper's ``acos`` formula returns 0 (NOTES.md item 17).
"""
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from quad_geometric_control.core.so3 import (
    cross, exp_so3, hat, is_rotation, log_so3, matrix_from_quat_wxyz, matrix_from_quat_xyzw,
    principal_angle, project_to_so3, quat_wxyz_from_matrix, quat_xyzw_from_matrix, se3_matrix,
    skew_part, vee)

N_RANDOM = 5000


def _unit(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


@pytest.fixture(scope='module')
def random_rotations():
    """5000 seeded random rotations, plus half turns and near-π cases (all quaternion
    branches of Shepperd's method)."""
    rng = np.random.default_rng(20180503)
    rots = list(Rotation.random(N_RANDOM, random_state=rng).as_matrix())
    for ax in np.eye(3):
        rots.append(Rotation.from_rotvec(math.pi * ax).as_matrix())
        rots.append(Rotation.from_rotvec((math.pi - 1e-7) * ax).as_matrix())
    for u in _unit(rng, 50):
        rots.append(Rotation.from_rotvec((math.pi - 1e-9) * u).as_matrix())
    rots.append(np.eye(3))
    return np.array(rots)


# ---------------------------------------------------------------------------- hat / vee
def test_hat_is_cross_product_and_vee_inverts_it():
    rng = np.random.default_rng(1)
    for _ in range(200):
        x, y = rng.normal(size=3), rng.normal(size=3)
        X = hat(x)
        assert np.array_equal(X, -X.T)
        np.testing.assert_allclose(X @ y, np.cross(x, y), rtol=0, atol=1e-14)
        np.testing.assert_allclose(cross(x, y), np.cross(x, y), rtol=0, atol=1e-14)
        assert np.array_equal(vee(X), x)
        # hat is a Lie algebra homomorphism: [x^, y^] = (x × y)^
        np.testing.assert_allclose(X @ hat(y) - hat(y) @ X, hat(np.cross(x, y)), atol=1e-13)


def test_skew_part_and_vee_of_general_matrix():
    rng = np.random.default_rng(2)
    M = rng.normal(size=(3, 3))
    S = skew_part(M)
    np.testing.assert_allclose(S, -S.T, atol=0)
    np.testing.assert_allclose(M - S, (M + M.T) / 2, atol=1e-15)
    np.testing.assert_allclose(vee(S), 0.5 * np.array([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0],
                                                       M[1, 0] - M[0, 1]]), atol=1e-15)


# ---------------------------------------------------------------------------- exp / log
def test_exp_matches_scipy_and_is_a_rotation():
    rng = np.random.default_rng(3)
    angles = np.concatenate([rng.uniform(0.0, math.pi, 2000), [0.0, 1e-13, 1e-10, 1e-7,
                                                                1e-6, 1.1e-6, math.pi]])
    axes = _unit(rng, angles.size)
    for th, u in zip(angles, axes):
        phi = th * u
        R = exp_so3(phi)
        np.testing.assert_allclose(R, Rotation.from_rotvec(phi).as_matrix(), rtol=0,
                                   atol=2e-15)
        assert np.max(np.abs(R.T @ R - np.eye(3))) < 2e-15
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)


@pytest.mark.parametrize('theta', [1e-13, 1e-10, 1e-8, 1e-6, 1e-3, 0.5, 2.0, 3.0,
                                   math.pi - 1e-3, math.pi - 1e-6, math.pi - 1e-7,
                                   math.pi - 1e-9])
def test_log_exp_round_trip_across_angles(theta):
    """log(exp(φ)) = φ with relative accuracy, from 1e-13 rad to within 1e-9 of π."""
    rng = np.random.default_rng(int(1e6 * theta) % 2**32)
    for u in _unit(rng, 200):
        phi = theta * u
        back = log_so3(exp_so3(phi))
        # near 0 the result must be relatively accurate, not just absolutely
        np.testing.assert_allclose(back, phi, rtol=0, atol=max(1e-15, 1e-10 * theta))
        assert np.linalg.norm(back) <= math.pi + 1e-15


def test_exp_log_round_trip_on_random_rotations(random_rotations):
    for R in random_rotations:
        phi = log_so3(R)
        assert np.linalg.norm(phi) <= math.pi + 1e-12
        np.testing.assert_allclose(exp_so3(phi), R, rtol=0, atol=5e-15)


def test_log_matches_scipy_rotvec(random_rotations):
    for R in random_rotations:
        ref = Rotation.from_matrix(R).as_rotvec()
        phi = log_so3(R)
        th = np.linalg.norm(ref)
        if th > math.pi - 1e-6:  # at π the sign of the vector is a free choice
            assert np.linalg.norm(phi) == pytest.approx(th, abs=1e-12)
            assert min(np.linalg.norm(phi - ref), np.linalg.norm(phi + ref)) < 1e-8
        else:
            np.testing.assert_allclose(phi, ref, rtol=0, atol=1e-12)


def test_log_of_exact_half_turns():
    for ax in np.eye(3):
        R = np.diag(2 * ax - 1.0)  # rotation by π about ax
        phi = log_so3(R)
        assert np.linalg.norm(phi) == pytest.approx(math.pi, abs=1e-15)
        assert abs(abs(phi @ ax) - math.pi) < 1e-15
        np.testing.assert_allclose(exp_so3(phi), R, atol=1e-15)


# ------------------------------------------------------------------ principal angle
@pytest.mark.parametrize('theta', [1e-12, 1e-9, 3e-9, 1e-8, 1e-5, 0.3, 2.5, math.pi - 1e-6])
def test_principal_angle_is_accurate_where_acos_fails(theta):
    rng = np.random.default_rng(7)
    for u in _unit(rng, 20):
        R = exp_so3(theta * u)
        assert principal_angle(R) == pytest.approx(theta, rel=1e-9, abs=1e-15)
    # The paper's formula, for contrast: at 1e-9 rad it returns 0 or an O(1e-8) value.
    R = exp_so3(np.array([theta, 0.0, 0.0]))
    acos_phi = math.acos(min(1.0, (np.trace(R) - 1.0) / 2.0))
    if theta <= 1e-8:
        assert abs(acos_phi - theta) > 0.5 * theta  # acos has lost everything


def test_principal_angle_equals_acos_formula_at_moderate_angles(random_rotations):
    for R in random_rotations[:1000]:
        c = (np.trace(R) - 1.0) / 2.0
        th = principal_angle(R)
        if -0.99 < c < 0.99:  # acos well conditioned here
            assert th == pytest.approx(math.acos(c), abs=1e-12)


# ---------------------------------------------------------------------- quaternions
def test_quaternions_match_scipy_both_orders(random_rotations):
    ref = Rotation.from_matrix(random_rotations)
    q_xyzw = ref.as_quat()  # scipy: scalar last
    q_xyzw = q_xyzw * np.where(q_xyzw[:, 3:] < 0.0, -1.0, 1.0)
    for R, qs in zip(random_rotations, q_xyzw):
        q = quat_xyzw_from_matrix(R)
        assert q[3] >= 0.0
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)
        if qs[3] > 1e-9:
            np.testing.assert_allclose(q, qs, rtol=0, atol=2e-15)
        else:  # w = 0: q and −q both have w ≥ 0
            assert min(np.linalg.norm(q - qs), np.linalg.norm(q + qs)) < 1e-14
        qw = quat_wxyz_from_matrix(R)
        np.testing.assert_array_equal(qw, np.roll(q, 1))  # [w, x, y, z] = roll of [x, y, z, w]
        np.testing.assert_allclose(matrix_from_quat_xyzw(qs), R, rtol=0, atol=5e-15)
        np.testing.assert_allclose(matrix_from_quat_wxyz(np.roll(qs, 1)), R, rtol=0,
                                   atol=5e-15)


def test_quaternion_to_matrix_matches_scipy_for_unnormalised_input():
    rng = np.random.default_rng(11)
    for q in rng.normal(size=(N_RANDOM, 4)) * rng.uniform(0.1, 10.0, size=(N_RANDOM, 1)):
        np.testing.assert_allclose(matrix_from_quat_xyzw(q), Rotation.from_quat(q).as_matrix(),
                                   rtol=0, atol=5e-15)
        # scipy's order is xyzw; the wxyz function must read the scalar first
        np.testing.assert_allclose(matrix_from_quat_wxyz(q),
                                   Rotation.from_quat(np.roll(q, -1)).as_matrix(), atol=5e-15)


def test_quaternion_order_convention_on_a_known_rotation():
    """90° about +z (FRD: yaw right). [w, x, y, z] = [cos 45°, 0, 0, sin 45°]."""
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    s = math.sqrt(0.5)
    np.testing.assert_allclose(quat_wxyz_from_matrix(R), [s, 0, 0, s], atol=1e-16)
    np.testing.assert_allclose(quat_xyzw_from_matrix(R), [0, 0, s, s], atol=1e-16)


@pytest.mark.parametrize('bad', [[0.0, 0.0, 0.0, 0.0], [np.nan, 0.0, 0.0, 1.0],
                                 [np.inf, 0.0, 0.0, 0.0]])
def test_bad_quaternion_is_rejected(bad):
    with pytest.raises(ValueError, match='quaternion'):
        matrix_from_quat_wxyz(bad)


# --------------------------------------------------------------- misc helpers
def test_is_rotation_and_projection():
    rng = np.random.default_rng(5)
    R = Rotation.random(random_state=rng).as_matrix()
    assert is_rotation(R)
    assert not is_rotation(-R)                      # det −1
    assert not is_rotation(R + 1e-6)                # not orthogonal
    assert not is_rotation(np.full((3, 3), np.nan))
    M = R + 1e-3 * rng.normal(size=(3, 3))
    P = project_to_so3(M)
    assert is_rotation(P, tol=1e-14)
    assert np.linalg.norm(P - R) < 3e-3
    assert is_rotation(project_to_so3(-np.eye(3)), tol=1e-14)  # reflection → rotation
    g = se3_matrix(R, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(g @ [0.0, 0.0, 0.0, 1.0], [1.0, 2.0, 3.0, 1.0])
    np.testing.assert_allclose(g[:3, :3], R)


def test_is_rotation_agrees_with_its_definition_on_the_matrix():
    """is_rotation works on the nine floats; the definition with arrays is
    max|RᵀR − I| ≤ tol and det R > 0 for finite R. Near the boundary they may differ by
    round-off only: a perturbation 10x inside or outside tol decides the same."""
    rng = np.random.default_rng(11)
    for k in range(2000):
        R = Rotation.random(random_state=rng).as_matrix()
        tol = 10.0 ** rng.uniform(-12, -3)
        scale = tol * (10.0 if k % 2 else 0.1) / 3.0
        M = R + scale * rng.normal(size=(3, 3))
        if k % 7 == 0:
            M = -M                                   # reflections
        ref = (np.max(np.abs(M.T @ M - np.eye(3))) <= tol) and np.linalg.det(M) > 0.0
        far = abs(np.max(np.abs(M.T @ M - np.eye(3))) - tol) > 1e-3 * tol
        if far:
            assert is_rotation(M, tol) == ref, (M, tol)
    for bad in (np.inf, -np.inf, np.nan):
        M = np.eye(3)
        M[1, 2] = bad
        assert not is_rotation(M)
    assert not is_rotation(np.eye(2)) and not is_rotation(np.zeros((3, 3)))


def test_unit_quat_rule_normalises_within_tolerance_and_rejects_beyond():
    from quad_geometric_control.core.so3 import QUAT_NORM_TOL, unit_quat_wxyz
    q = np.array([0.3, -0.2, 0.5, 0.7])
    q /= np.linalg.norm(q)
    for scale in (1.0 - 0.99 * QUAT_NORM_TOL, 1.0, 1.0 + 0.99 * QUAT_NORM_TOL):
        np.testing.assert_allclose(unit_quat_wxyz(*(scale * q)), q, atol=1e-15)
    for scale in (1.0 - 1.01 * QUAT_NORM_TOL, 1.0 + 1.01 * QUAT_NORM_TOL, 0.0):
        with pytest.raises(ValueError, match='my_field'):
            unit_quat_wxyz(*(scale * q), name='my_field')
