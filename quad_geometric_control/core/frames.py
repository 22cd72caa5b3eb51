"""Frame conversions between the core convention and REP-103 (no ROS import).

The core uses the paper's convention: inertial frame with e3 **down** (NED: x north,
y east, z down; gravity is +m g e3) and body frame FRD (x forward, y right, z down),
thrust along −b3. PX4 uses the same NED/FRD, so a MAVLink pose enters the core with
no conversion. ROS topics use REP-103/105: world ENU (``map`` by default, or ``odom``:
parameter ``world_frame``, :data:`WORLD_FRAMES`), body FLU (``base_link``).

    v_enu = A v_ned,   A = [[0,1,0],[1,0,0],[0,0,-1]]   (A = Aᵀ = A⁻¹)
    v_flu = B v_frd,   B = diag(1, -1, -1)              (B = Bᵀ = B⁻¹)
    R_enu_flu = A R_ned_frd B

Both A and B are involutions, so every function here is its own inverse in form; both
directions are spelled out so that call sites read with the frame in the name.
"""
from __future__ import annotations

import numpy as np

#: the world frames odometry may be given in (REP-105): ``map`` (the default) or ``odom``
#: (the continuous local frame). Both are ENU; the name is the only difference.
WORLD_FRAMES = ('map', 'odom')
BODY_FRAME = 'base_link'

A_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
B_FLU_FRD = np.diag([1.0, -1.0, -1.0])


def enu_from_ned(v_ned) -> np.ndarray:
    """Inertial vector NED → ENU (positions, velocities, accelerations, forces)."""
    v = np.asarray(v_ned, dtype=float)
    return np.array([v[1], v[0], -v[2]])


def ned_from_enu(v_enu) -> np.ndarray:
    """Inertial vector ENU → NED."""
    v = np.asarray(v_enu, dtype=float)
    return np.array([v[1], v[0], -v[2]])


def flu_from_frd(v_frd) -> np.ndarray:
    """Body vector FRD → FLU (angular velocity, torque, body velocity, body force)."""
    v = np.asarray(v_frd, dtype=float)
    return np.array([v[0], -v[1], -v[2]])


def frd_from_flu(v_flu) -> np.ndarray:
    """Body vector FLU → FRD."""
    v = np.asarray(v_flu, dtype=float)
    return np.array([v[0], -v[1], -v[2]])


def R_enu_flu_from_R_ned_frd(R_ned_frd) -> np.ndarray:
    """Attitude (body → inertial) FRD→NED into FLU→ENU: ``A R B``."""
    R = np.asarray(R_ned_frd, dtype=float)
    # A R B: rows swapped (0↔1) and row 2 negated, then columns 1,2 negated.
    return np.array([
        [R[1, 0], -R[1, 1], -R[1, 2]],
        [R[0, 0], -R[0, 1], -R[0, 2]],
        [-R[2, 0], R[2, 1], R[2, 2]],
    ])


def R_ned_frd_from_R_enu_flu(R_enu_flu) -> np.ndarray:
    """Attitude FLU→ENU into FRD→NED: ``A R B`` (A, B involutions)."""
    return R_enu_flu_from_R_ned_frd(R_enu_flu)


def yaw_ned_from_yaw_enu(yaw_enu: float) -> float:
    """Heading about the vertical: ENU yaw (from east, counter-clockwise seen from above)
    to NED yaw (from north, clockwise seen from above): ``ψ_ned = π/2 − ψ_enu``."""
    return float(np.pi / 2.0 - yaw_enu)


def yaw_enu_from_yaw_ned(yaw_ned: float) -> float:
    """NED heading → ENU heading (same formula as the inverse)."""
    return float(np.pi / 2.0 - yaw_ned)
