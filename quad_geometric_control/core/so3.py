"""SO(3) and SE(3) helpers.

Conventions
-----------
* ``hat(x)`` is the paper's ``x^×`` of eq. (4); ``vee`` is its inverse.
* A rotation matrix ``R`` maps body coordinates to inertial coordinates (paper §2.1).
* Quaternions carry their component order in the name: ``quat_wxyz`` (scalar first, the
  order of PX4/MAVLink) and ``quat_xyzw`` (scalar last, the order of geometry_msgs and
  scipy). Returned quaternions have a non-negative scalar part.

Every function works on a single 3-vector / 3×3 matrix; functions whose name ends in
``_batch`` take a leading batch axis. Small-vector code is written out by hand: numpy's
generic routines (``np.cross``, ``np.linalg.norm``) cost 5–20 µs per call on 3-vectors,
and these helpers are called several times per control step. Tests check every fast
path against scipy's ``Rotation`` and against the generic numpy expression.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = [
    'hat', 'vee', 'cross', 'exp_so3', 'log_so3', 'principal_angle', 'skew_part',
    'quat_wxyz_from_matrix', 'quat_wxyz_from_elements', 'log_so3_elements',
    'matrix_from_quat_wxyz', 'quat_xyzw_from_matrix',
    'matrix_from_quat_xyzw', 'is_rotation', 'project_to_so3', 'se3_matrix',
    'unit_quat_wxyz', 'QUAT_NORM_TOL',
]

_SMALL = 1e-8  # below this rotation angle the series expansions are exact to round-off


def hat(x) -> np.ndarray:
    """Skew-symmetric matrix ``x^×`` of a 3-vector, eq. (4): ``hat(x) @ y == x × y``."""
    x0, x1, x2 = float(x[0]), float(x[1]), float(x[2])
    return np.array([[0.0, -x2, x1], [x2, 0.0, -x0], [-x1, x0, 0.0]])


def vee(X) -> np.ndarray:
    """Inverse of :func:`hat`: the 3-vector of a skew-symmetric 3×3 matrix (eq. 4).

    Only the strictly skew part is read (``X[2,1], X[0,2], X[1,0]``); use
    :func:`skew_part` first if ``X`` is not exactly skew.
    """
    return np.array([X[2, 1], X[0, 2], X[1, 0]], dtype=float)


def skew_part(X) -> np.ndarray:
    """``(X − Xᵀ)/2``."""
    X = np.asarray(X, dtype=float)
    return 0.5 * (X - X.T)


def cross(a, b) -> np.ndarray:
    """``a × b`` for 3-vectors, written out (≈ 15× faster than ``np.cross`` here)."""
    a0, a1, a2 = a[0], a[1], a[2]
    b0, b1, b2 = b[0], b[1], b[2]
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def exp_so3(phi) -> np.ndarray:
    """Exponential map so(3) → SO(3): ``exp(hat(phi))`` by Rodrigues' formula.

    ``phi``: rotation vector (3,), rad. Exact to round-off for every angle; near 0 the
    coefficients use their Taylor series.
    """
    p0, p1, p2 = float(phi[0]), float(phi[1]), float(phi[2])
    th2 = p0 * p0 + p1 * p1 + p2 * p2
    if th2 < _SMALL * _SMALL * 1e4:  # θ < 1e-6: series to O(θ⁴), error < 1e-24
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / th2
    # R = I + a K + b K², K = hat(phi); K² = phi phiᵀ − θ² I
    return np.array([
        [1.0 + b * (p0 * p0 - th2), -a * p2 + b * p0 * p1, a * p1 + b * p0 * p2],
        [a * p2 + b * p0 * p1, 1.0 + b * (p1 * p1 - th2), -a * p0 + b * p1 * p2],
        [-a * p1 + b * p0 * p2, a * p0 + b * p1 * p2, 1.0 + b * (p2 * p2 - th2)],
    ])


def log_so3(R) -> np.ndarray:
    """Logarithm SO(3) → so(3) as a rotation vector (3,), angle in [0, π].

    Goes through the unit quaternion, ``phi = 2 atan2(|q_v|, q_w) q_v/|q_v|``, which is
    well conditioned at every angle, including near 0 (where ``acos`` of the trace loses
    all precision, NOTES.md item 17) and near π (where the skew part vanishes).
    """
    return np.array(log_so3_elements(R[0][0], R[0][1], R[0][2], R[1][0], R[1][1], R[1][2],
                                     R[2][0], R[2][1], R[2][2]))


def log_so3_elements(r00, r01, r02, r10, r11, r12, r20, r21, r22) -> tuple:
    """:func:`log_so3` of the matrix given row by row as nine floats; returns a 3-tuple.

    The scalar form lets the fast position law (core/laws/position.py) take the log map
    without building small arrays; :func:`log_so3` calls it, so both agree bit for bit.
    """
    w, x, y, z = quat_wxyz_from_elements(r00, r01, r02, r10, r11, r12, r20, r21, r22)
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        # θ ≈ 2 s/w; factor 2/w to first order (error O(s³))
        k = 2.0 / w
    else:
        k = 2.0 * math.atan2(s, w) / s
    return (k * x, k * y, k * z)


def principal_angle(Q) -> float:
    """Attitude error angle Φ of Q (rad), §6.2: ``Φ = arccos((tr Q − 1)/2)``.

    Computed as the norm of the rotation vector (the log map), which equals the paper's
    formula but keeps full relative precision for Φ ≪ 1 (NOTES.md item 17).
    """
    w, x, y, z = quat_wxyz_from_elements(Q[0][0], Q[0][1], Q[0][2], Q[1][0], Q[1][1],
                                         Q[1][2], Q[2][0], Q[2][1], Q[2][2])
    s = math.sqrt(x * x + y * y + z * z)
    return 2.0 * math.atan2(s, w)


def quat_wxyz_from_matrix(R) -> np.ndarray:
    """Unit quaternion ``[w, x, y, z]`` (w ≥ 0) of a rotation matrix.

    Shepperd's method: the largest of the four squared components is taken from the
    diagonal, the others from off-diagonal sums, so the result is accurate everywhere.
    """
    return np.array(quat_wxyz_from_elements(R[0][0], R[0][1], R[0][2], R[1][0], R[1][1],
                                            R[1][2], R[2][0], R[2][1], R[2][2]))


def quat_wxyz_from_elements(r00, r01, r02, r10, r11, r12, r20, r21, r22) -> tuple:
    """:func:`quat_wxyz_from_matrix` of the matrix given row by row; returns (w, x, y, z)."""
    tr = r00 + r11 + r22
    if tr >= r00 and tr >= r11 and tr >= r22:
        s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
        w, x, y, z = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif r00 >= r11 and r00 >= r22:
        s = 2.0 * math.sqrt(max(1.0 + r00 - r11 - r22, 0.0))
        w, x, y, z = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif r11 >= r22:
        s = 2.0 * math.sqrt(max(1.0 + r11 - r00 - r22, 0.0))
        w, x, y, z = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 + r22 - r00 - r11, 0.0))
        w, x, y, z = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return (w / n, x / n, y / n, z / n)


#: A quaternion from outside (a message, a parameter) whose norm is within this of 1 is
#: normalised; farther off, it is rejected. 1 %: float32 round-off is ~1e-7 and a
#: quaternion typed with two or three digits passes (|(0, 0, 0.38, 0.92)| = 0.995), while
#: one that is 1 % off the unit sphere is not a rotation anybody meant (issue 13: a
#: waypoint with (0, 0, 0.1, 0.1), norm 0.14, was read as a heading 89° off).
QUAT_NORM_TOL = 1e-2


def unit_quat_wxyz(w: float, x: float, y: float, z: float, name: str = 'quaternion',
                   tol: float = QUAT_NORM_TOL) -> tuple:
    """The one rule for quaternions that come from outside: (w, x, y, z) normalised.

    Raises ValueError naming ``name`` when a component is not finite, the quaternion is
    zero, or its norm differs from 1 by more than ``tol`` (:data:`QUAT_NORM_TOL`). Used by
    every conversion of odometry, attitude targets and waypoints (ros/wire/conversions.py), by
    MAVLink telemetry (mavlink/setpoints.py) and by the initial attitude parameter.
    """
    n2 = w * w + x * x + y * y + z * z
    if not (math.isfinite(n2) and n2 > 0.0):
        raise ValueError(f'{name} must be a finite non-zero quaternion, got (w, x, y, z) = '
                         f'({w}, {x}, {y}, {z})')
    n = math.sqrt(n2)
    if abs(n - 1.0) > tol:
        raise ValueError(f'{name} is not a unit quaternion: norm {n:.6g} (within {tol:g} of 1 '
                         f'it would be normalised), got (w, x, y, z) = ({w}, {x}, {y}, {z})')
    return (w / n, x / n, y / n, z / n)


def matrix_from_quat_wxyz(q) -> np.ndarray:
    """Rotation matrix of a quaternion ``[w, x, y, z]`` (normalised here; must be non-zero)."""
    w, x, y, z = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    n2 = w * w + x * x + y * y + z * z
    if not (n2 > 0.0) or not math.isfinite(n2):
        raise ValueError(f'quaternion must be finite and non-zero, got {list(q)}')
    s = 2.0 / n2
    return np.array([
        [1.0 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)],
        [s * (x * y + w * z), 1.0 - s * (x * x + z * z), s * (y * z - w * x)],
        [s * (x * z - w * y), s * (y * z + w * x), 1.0 - s * (x * x + y * y)],
    ])


def quat_xyzw_from_matrix(R) -> np.ndarray:
    """Unit quaternion ``[x, y, z, w]`` (w ≥ 0): geometry_msgs / scipy order."""
    w, x, y, z = quat_wxyz_from_matrix(R)
    return np.array([x, y, z, w])


def matrix_from_quat_xyzw(q) -> np.ndarray:
    """Rotation matrix of a quaternion ``[x, y, z, w]``."""
    return matrix_from_quat_wxyz((q[3], q[0], q[1], q[2]))


def is_rotation(R, tol: float = 1e-9) -> bool:
    """True if R is finite, ``‖RᵀR − I‖_max ≤ tol`` and ``det R > 0``.

    On the nine floats (no array temporaries: it checks every setpoint the bridge sends)."""
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        return False
    (a, b, c), (d, e, f), (g, h, i) = R.tolist()
    if not math.isfinite(a + b + c + d + e + f + g + h + i):
        return False          # a NaN, or an inf (inf − inf is NaN too)
    # the entries of RᵀR − I: column dot products
    dev = max(abs(a * a + d * d + g * g - 1.0), abs(b * b + e * e + h * h - 1.0),
              abs(c * c + f * f + i * i - 1.0), abs(a * b + d * e + g * h),
              abs(a * c + d * f + g * i), abs(b * c + e * f + h * i))
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    return dev <= tol and det > 0.0


def project_to_so3(M) -> np.ndarray:
    """Closest rotation to M in the Frobenius norm (SVD). For sanitising inputs only."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=float))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def se3_matrix(R, b) -> np.ndarray:
    """Pose g = [[R, b], [0, 1]] ∈ SE(3), eq. (1)."""
    g = np.eye(4)
    g[:3, :3] = R
    g[:3, 3] = b
    return g
