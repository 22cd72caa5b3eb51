"""SET_ATTITUDE_TARGET setpoints and telemetry conversion: pure functions, no I/O.

Frames. PX4 uses NED (inertial) and FRD (body), which is also the core convention
(DESIGN.md §3), so no frame conversion happens here: the attitude R_d of the core
(body FRD → NED) goes out as the quaternion PX4 expects — the rotation from body FRD to
NED, Hamilton, ``q = [w, x, y, z]`` (``docs/en/flight_modes/offboard.md``: "the quaternion
represents the rotation between the drone body FRD frame and the NED frame";
``mavlink_receiver.cpp`` copies ``SET_ATTITUDE_TARGET.q`` into ``matrix::Quatf`` as is).

Thrust. PX4 accepts no thrust in newtons over MAVLink: ``SET_ATTITUDE_TARGET.thrust`` is a
normalised collective thrust in [0, 1], which ``MavlinkReceiver::fill_thrust`` writes as
``thrust_body[2] = −thrust`` for multicopters (thrust along −z of FRD, as in the core,
where f ≥ 0 acts along −b3). :class:`ThrustModel` maps newtons to that number.

Type mask (``mavlink_receiver.cpp``, ``handle_message_set_attitude_target``): the
attitude is used unless ATTITUDE_IGNORE (bit 7) is set; body rates are used only if
the attitude is ignored and neither ROLL_RATE_IGNORE (bit 0) nor PITCH_RATE_IGNORE
(bit 1) is set; the thrust is used unless THROTTLE_IGNORE (bit 6) is set. Every accepted
message also counts as the offboard "proof of life" (``offboard_control_mode``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..core.so3 import (QUAT_NORM_TOL, is_rotation, matrix_from_quat_wxyz,
                        quat_wxyz_from_matrix, unit_quat_wxyz)
from ..core.thrust import LINEAR, ThrustCurve
from ..core.types import RigidBodyState
from .messages import mavlink2

__all__ = [
    'ThrustModel', 'ThrustCurve', 'NormalisedThrust', 'AttitudeTargetSetpoint', 'TelemetryError',
    'TYPE_MASK_ATTITUDE_THRUST', 'TYPE_MASK_BODY_RATES_THRUST', 'TYPE_MASK_POSITION_TARGET',
    'PositionTargetSetpoint', 'position_target_setpoint',
    'attitude_thrust_setpoint', 'body_rates_thrust_setpoint',
    'state_from_odometry', 'state_from_local_position_attitude',
]

#: Attitude + thrust: ignore the three body rates (bits 0, 1, 2).
TYPE_MASK_ATTITUDE_THRUST = (mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                             | mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                             | mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)
#: Body rates + thrust: ignore the attitude (bit 7).
TYPE_MASK_BODY_RATES_THRUST = mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE

_IDENTITY_QUAT_WXYZ = (1.0, 0.0, 0.0, 0.0)


class NormalisedThrust(NamedTuple):
    """A normalised thrust ``value`` ∈ [0, 1] and whether the request was clamped."""

    value: float
    saturated: bool


@dataclass(frozen=True)
class ThrustModel:
    """Map between collective thrust f (N, along −b3) and PX4's normalised thrust u ∈ [0, 1].

    f(u) = f_max · c(u), with c the airframe's thrust curve (:class:`~..core.thrust.ThrustCurve`:
    linear, PX4's quadratic THR_MDL_FAC model, or rotor speed linear in u with thrust
    ∝ ω²); u = c⁻¹(f / f_max), clamped to [0, 1].

    * ``ThrustModel.linear(f_max)`` — u = f / f_max, with f_max the thrust at full
      throttle (N). This is PX4 SIH's rotor model (thrust linear in the normalised motor
      command, ``SIH_T_MAX`` per rotor) and what a vehicle whose THR_MDL_FAC matches its
      motors does.
    * ``ThrustModel.from_hover_thrust(hover_thrust, mass, g, curve)`` — calibrated from the
      normalised thrust that hovers the vehicle (PX4's ``MPC_THR_HOVER``, or the hover
      thrust estimator's value): f_max = m g / c(hover_thrust). With the linear curve
      u = hover_thrust · f / (m g).

    Attributes
    ----------
    f_max : thrust at u = 1, N (> 0).
    kind : ``'linear'`` or ``'hover'`` (how it was specified).
    hover_thrust : normalised hover thrust for ``'hover'`` (∈ (0, 1)), else ``None``.
    curve : the thrust curve c(u) (default linear).
    """

    f_max: float
    kind: str = 'linear'
    hover_thrust: float | None = None
    curve: ThrustCurve = LINEAR

    def __post_init__(self):
        f_max = float(self.f_max)
        if not math.isfinite(f_max) or f_max <= 0.0:
            raise ValueError(f'ThrustModel.f_max must be finite and > 0 (N), got {self.f_max!r}')
        if self.kind not in ('linear', 'hover'):
            raise ValueError(f"ThrustModel.kind must be 'linear' or 'hover', got {self.kind!r}")
        if not isinstance(self.curve, ThrustCurve):
            raise ValueError(f'ThrustModel.curve must be a ThrustCurve, got {self.curve!r}')
        object.__setattr__(self, 'f_max', f_max)

    @classmethod
    def linear(cls, f_max: float, curve: ThrustCurve = LINEAR) -> 'ThrustModel':
        """f = f_max c(u) (f_max in N; c linear by default)."""
        return cls(f_max=f_max, kind='linear', curve=curve)

    @classmethod
    def from_hover_thrust(cls, hover_thrust: float, mass: float, g: float = 9.81,
                          curve: ThrustCurve = LINEAR) -> 'ThrustModel':
        """f = m g c(u) / c(hover_thrust); hover_thrust ∈ (0, 1), mass in kg, g in m/s²."""
        ht, m, g = float(hover_thrust), float(mass), float(g)
        if not (0.0 < ht < 1.0):
            raise ValueError(f'hover_thrust must lie in (0, 1), got {hover_thrust!r}')
        if not math.isfinite(m) or m <= 0.0:
            raise ValueError(f'mass must be finite and > 0 (kg), got {mass!r}')
        if not math.isfinite(g) or g <= 0.0:
            raise ValueError(f'g must be finite and > 0 (m/s^2), got {g!r}')
        return cls(f_max=m * g / curve.c(ht), kind='hover', hover_thrust=ht, curve=curve)

    def with_hover_thrust(self, hover_thrust: float, mass: float, g: float = 9.81) -> 'ThrustModel':
        """The same curve recalibrated to a new hover thrust (e.g. an online estimate)."""
        return ThrustModel.from_hover_thrust(hover_thrust, mass, g, self.curve)

    def normalise(self, f: float) -> NormalisedThrust:
        """Normalised thrust of f (N), clamped to [0, 1]; ``saturated`` if clamped."""
        f = float(f)
        if not math.isfinite(f):
            raise ValueError(f'thrust f must be finite (N), got {f}')
        c = f / self.f_max
        if c > 1.0:
            return NormalisedThrust(1.0, True)
        if c < self.curve.c(0.0):           # less than u = 0 gives (linear: f < 0)
            return NormalisedThrust(0.0, True)
        return NormalisedThrust(self.curve.inverse(c), False)

    def force(self, u: float) -> float:
        """Thrust (N) of a normalised command u, clamped to [0, 1] first (NaN → 0)."""
        u = float(u)
        if not (u > 0.0):          # also catches NaN
            return self.f_max * self.curve.c(0.0)
        return self.f_max * self.curve.c(min(u, 1.0))


@dataclass(frozen=True)
class AttitudeTargetSetpoint:
    """A built SET_ATTITUDE_TARGET and what went into it.

    Attributes
    ----------
    message : pymavlink ``MAVLink_set_attitude_target_message`` (common dialect).
    mode : ``'attitude'`` or ``'body_rates'``.
    thrust : normalised thrust written into the message, ∈ [0, 1].
    thrust_saturated : True if the requested thrust was outside [0, f_max] and clamped.
    """

    message: object
    mode: str
    thrust: float
    thrust_saturated: bool


def _check_ids(target_system, target_component, time_boot_ms):
    for name, val, hi in (('target_system', target_system, 255),
                          ('target_component', target_component, 255),
                          ('time_boot_ms', time_boot_ms, 2 ** 32 - 1)):
        if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or not 0 <= val <= hi:
            raise ValueError(f'{name} must be an integer in [0, {hi}], got {val!r}')
    return int(target_system), int(target_component), int(time_boot_ms)


def attitude_thrust_setpoint(R_d, f, thrust_model: ThrustModel, *, target_system: int,
                             target_component: int, time_boot_ms: int) -> AttitudeTargetSetpoint:
    """SET_ATTITUDE_TARGET for attitude + thrust (body rates ignored).

    Parameters
    ----------
    R_d : (3, 3) desired attitude, body FRD → NED (core frame; eq. 21). Must be a rotation
        (‖R_dᵀR_d − I‖ ≤ 1e-6, det > 0).
    f : desired collective thrust along −b3, N (eq. 18).
    thrust_model : maps f to the normalised thrust.
    target_system, target_component : the vehicle (autopilot) ids.
    time_boot_ms : sender's time since boot, ms (uint32).

    The quaternion is ``[w, x, y, z]`` with w ≥ 0 (q and −q are the same attitude).
    """
    ts, tc, tb = _check_ids(target_system, target_component, time_boot_ms)
    R = np.asarray(R_d, dtype=float)
    if R.shape != (3, 3) or not is_rotation(R, tol=1e-6):
        raise ValueError(f'R_d must be a 3x3 rotation matrix (body FRD -> NED), got {R.tolist()}')
    thrust = thrust_model.normalise(f)
    q = quat_wxyz_from_matrix(R)
    msg = mavlink2.MAVLink_set_attitude_target_message(
        time_boot_ms=tb, target_system=ts, target_component=tc,
        type_mask=TYPE_MASK_ATTITUDE_THRUST, q=[float(x) for x in q],
        body_roll_rate=0.0, body_pitch_rate=0.0, body_yaw_rate=0.0, thrust=thrust.value)
    return AttitudeTargetSetpoint(msg, 'attitude', thrust.value, thrust.saturated)


def body_rates_thrust_setpoint(Omega_d_frd, f, thrust_model: ThrustModel, *, target_system: int,
                               target_component: int, time_boot_ms: int) -> AttitudeTargetSetpoint:
    """SET_ATTITUDE_TARGET for body rates + thrust (attitude ignored).

    Parameters
    ----------
    Omega_d_frd : (3,) desired body angular velocity, FRD, rad/s (roll, pitch, yaw rate).
    f : desired collective thrust along −b3, N.
    thrust_model, target_system, target_component, time_boot_ms : as in
        :func:`attitude_thrust_setpoint`.

    The (ignored) quaternion field is sent as the identity [1, 0, 0, 0].
    """
    ts, tc, tb = _check_ids(target_system, target_component, time_boot_ms)
    w = np.asarray(Omega_d_frd, dtype=float)
    if w.shape != (3,) or not np.all(np.isfinite(w)):
        raise ValueError(f'Omega_d_frd must be a finite 3-vector (rad/s), got {w.tolist()}')
    thrust = thrust_model.normalise(f)
    msg = mavlink2.MAVLink_set_attitude_target_message(
        time_boot_ms=tb, target_system=ts, target_component=tc,
        type_mask=TYPE_MASK_BODY_RATES_THRUST, q=list(_IDENTITY_QUAT_WXYZ),
        body_roll_rate=float(w[0]), body_pitch_rate=float(w[1]), body_yaw_rate=float(w[2]),
        thrust=thrust.value)
    return AttitudeTargetSetpoint(msg, 'body_rates', thrust.value, thrust.saturated)


#: SET_POSITION_TARGET_LOCAL_NED with position, velocity, acceleration and yaw (yaw rate
#: ignored; acceleration as a feed-forward, not a force): PX4's own position controller
#: flies the reference (mavlink_receiver.cpp → trajectory_setpoint; mc_pos_control).
TYPE_MASK_POSITION_TARGET = mavlink2.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE


@dataclass(frozen=True)
class PositionTargetSetpoint:
    """A built SET_POSITION_TARGET_LOCAL_NED (``mode`` ``'position'``; no thrust of ours:
    ``thrust`` is NaN, never saturated)."""

    message: object
    mode: str = 'position'
    thrust: float = math.nan
    thrust_saturated: bool = False


def position_target_setpoint(b, v, a, yaw: float, *, target_system: int, target_component: int,
                             time_boot_ms: int) -> PositionTargetSetpoint:
    """SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED) for PX4's position controller:
    position ``b`` (m), velocity ``v`` (m/s) and acceleration feed-forward ``a`` (m/s²), all
    NED (3,), and heading ``yaw`` (rad, NED). This hands position control to PX4 — it is
    the comparison against PX4's own controller (``mode: position``), not our law."""
    ts, tc, tb = _check_ids(target_system, target_component, time_boot_ms)
    vals = []
    for name, x in (('b', b), ('v', v), ('a', a)):
        arr = np.asarray(x, dtype=float)
        if arr.shape != (3,) or not np.all(np.isfinite(arr)):
            raise ValueError(f'{name} must be a finite NED 3-vector, got {arr.tolist()}')
        vals.append([float(c) for c in arr])
    yaw = float(yaw)
    if not math.isfinite(yaw):
        raise ValueError(f'yaw must be finite (rad), got {yaw}')
    (x, y, z), (vx, vy, vz), (ax, ay, az) = vals
    msg = mavlink2.MAVLink_set_position_target_local_ned_message(
        time_boot_ms=tb, target_system=ts, target_component=tc,
        coordinate_frame=mavlink2.MAV_FRAME_LOCAL_NED, type_mask=TYPE_MASK_POSITION_TARGET,
        x=x, y=y, z=z, vx=vx, vy=vy, vz=vz, afx=ax, afy=ay, afz=az, yaw=yaw, yaw_rate=0.0)
    return PositionTargetSetpoint(msg)


# ---------------------------------------------------------------------------------------
# Telemetry → core state
# ---------------------------------------------------------------------------------------

class TelemetryError(ValueError):
    """A telemetry message that cannot be turned into a state (the reason is the text)."""


def _finite3(values, what: str) -> np.ndarray:
    a = np.array([float(x) for x in values])
    if not np.all(np.isfinite(a)):
        raise TelemetryError(f'{what} must be finite, got {a.tolist()}')
    return a


def _rotation_from_quat(q, what: str, norm_tol: float) -> np.ndarray:
    """The one quaternion rule (core.so3.unit_quat_wxyz), as a TelemetryError."""
    q = [float(x) for x in q]
    if len(q) != 4:
        raise TelemetryError(f'{what} must be 4 finite numbers [w, x, y, z], got {q}')
    try:
        return matrix_from_quat_wxyz(unit_quat_wxyz(*q, name=what, tol=norm_tol))
    except ValueError as exc:
        raise TelemetryError(str(exc)) from None


_LOCAL_FRAMES = (mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_LOCAL_FRD)


def state_from_odometry(msg, *, t: float | None = None, norm_tol: float = QUAT_NORM_TOL) -> RigidBodyState:
    """Core state (NED/FRD) from an ODOMETRY message.

    * ``frame_id`` (pose frame) must be MAV_FRAME_LOCAL_NED, or MAV_FRAME_LOCAL_FRD (PX4's
      local frame when the heading is not aligned with north: still z down, so it is an
      acceptable inertial frame for the core).
    * ``child_frame_id`` (frame of the linear velocity): MAV_FRAME_LOCAL_NED /
      MAV_FRAME_LOCAL_FRD — velocity already inertial (what current PX4 streams,
      ``streams/ODOMETRY.hpp``: VELOCITY_FRAME_NED → LOCAL_NED); or MAV_FRAME_BODY_FRD —
      body velocity ν, rotated here into v = R ν (older PX4 streams, and the MAVLink
      convention for external odometry). Any other frame is rejected.
    * ``rollspeed, pitchspeed, yawspeed`` are body FRD rates, rad/s.
    * ``quality == -1`` (odometry failed per MAVLink) is rejected.

    Parameters
    ----------
    msg : pymavlink ODOMETRY message.
    t : timestamp of the returned state, s; default ``time_usec · 1e-6`` (vehicle clock).
    norm_tol : accepted deviation of |q| from 1 (the quaternion is then normalised).

    Raises TelemetryError naming the field on NaN or malformed content.
    """
    if msg.frame_id not in _LOCAL_FRAMES:
        raise TelemetryError(f'ODOMETRY.frame_id {msg.frame_id} unsupported: expected '
                             f'MAV_FRAME_LOCAL_NED (1) or MAV_FRAME_LOCAL_FRD (20)')
    if getattr(msg, 'quality', 0) == -1:
        raise TelemetryError('ODOMETRY.quality is -1: the sender reports odometry failure')
    R = _rotation_from_quat(msg.q, 'ODOMETRY.q', norm_tol)
    b = _finite3((msg.x, msg.y, msg.z), 'ODOMETRY position (x, y, z)')
    vel = _finite3((msg.vx, msg.vy, msg.vz), 'ODOMETRY velocity (vx, vy, vz)')
    Omega = _finite3((msg.rollspeed, msg.pitchspeed, msg.yawspeed),
                     'ODOMETRY body rates (rollspeed, pitchspeed, yawspeed)')
    if msg.child_frame_id in _LOCAL_FRAMES:
        v = vel
    elif msg.child_frame_id == mavlink2.MAV_FRAME_BODY_FRD:
        v = R @ vel
    else:
        raise TelemetryError(f'ODOMETRY.child_frame_id {msg.child_frame_id} unsupported: '
                             f'expected MAV_FRAME_LOCAL_NED (1), MAV_FRAME_LOCAL_FRD (20) or '
                             f'MAV_FRAME_BODY_FRD (12)')
    stamp = float(msg.time_usec) * 1e-6 if t is None else float(t)
    return RigidBodyState(R=R, b=b, v=v, Omega=Omega, t=stamp)


def state_from_local_position_attitude(lpos, attq, *, t: float | None = None,
                                       max_skew_s: float = 0.1,
                                       norm_tol: float = QUAT_NORM_TOL) -> RigidBodyState:
    """Core state from LOCAL_POSITION_NED (b, v in NED) + ATTITUDE_QUATERNION (R, Ω).

    ATTITUDE_QUATERNION's ``q1..q4`` are [w, x, y, z] of body FRD → NED and its rates are
    body FRD; ``repr_offset_q`` is a display offset (tailsitters) and is not applied.
    The two messages are stamped with ``time_boot_ms``; they are refused if more than
    ``max_skew_s`` apart. The state is stamped with the attitude time (s, vehicle clock)
    unless ``t`` is given.
    """
    R = _rotation_from_quat((attq.q1, attq.q2, attq.q3, attq.q4), 'ATTITUDE_QUATERNION.q',
                            norm_tol)
    Omega = _finite3((attq.rollspeed, attq.pitchspeed, attq.yawspeed),
                     'ATTITUDE_QUATERNION body rates')
    b = _finite3((lpos.x, lpos.y, lpos.z), 'LOCAL_POSITION_NED position (x, y, z)')
    v = _finite3((lpos.vx, lpos.vy, lpos.vz), 'LOCAL_POSITION_NED velocity (vx, vy, vz)')
    skew = abs(int(attq.time_boot_ms) - int(lpos.time_boot_ms)) * 1e-3
    if skew > max_skew_s:
        raise TelemetryError(f'LOCAL_POSITION_NED and ATTITUDE_QUATERNION are {skew:.3f} s '
                             f'apart (> {max_skew_s} s)')
    stamp = int(attq.time_boot_ms) * 1e-3 if t is None else float(t)
    return RigidBodyState(R=R, b=b, v=v, Omega=Omega, t=stamp)
