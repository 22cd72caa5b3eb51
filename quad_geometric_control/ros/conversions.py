"""Messages ↔ core types: the only module that knows both (DESIGN §2–3).

On the wire everything is REP-103/105: world ``map`` is ENU, body ``base_link`` is FLU.
The core is NED/FRD (``core/frames.py``). Quaternions in messages are geometry_msgs'
(x, y, z, w).

Topic contents (the README's topic table is the reference):

* ``odom`` nav_msgs/Odometry: pose of base_link in map (ENU); twist in base_link (FLU),
  linear = body velocity, angular = body rate (nav_msgs convention: twist in child frame).
* ``reference`` trajectory_msgs/MultiDOFJointTrajectory, one point, two joints:
  joint ``base_link``: transform = (b_d, heading quaternion), velocity = (v_d, yaw rate
  about z), acceleration = (a_d, yaw acceleration); joint ``base_link_jerk_snap``:
  velocity.linear = jerk, acceleration.linear = snap. All ENU.
* ``attitude_target`` MultiDOFJointTrajectory, one point, joint ``base_link``:
  transform = (b_d, R_d as ENU/FLU quaternion), velocity.angular = Ω_d (FLU),
  acceleration.angular = Ω̇_d (FLU), acceleration.linear = φ̄_c/m (ENU).
* ``wrench_cmd`` geometry_msgs/WrenchStamped in base_link: force = (0, 0, f) (thrust is
  along +z FLU, i.e. −b3 FRD), torque = τ (FLU).
* ``rotor_cmd`` sensor_msgs/JointState: names rotor_1..rotor_4, velocity = ω̄_i (rad/s).
* ``waypoints`` / ``planned_path`` nav_msgs/Path in map (ENU).
"""
from __future__ import annotations

import math

import numpy as np
from builtin_interfaces.msg import Duration, Time
from geometry_msgs.msg import (Point, Pose, PoseStamped, Quaternion, Transform, Twist,
                               Vector3, WrenchStamped)
from nav_msgs.msg import Odometry, Path
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import MultiDOFJointTrajectory, MultiDOFJointTrajectoryPoint

from ..core import frames
from ..core.so3 import matrix_from_quat_xyzw, quat_xyzw_from_matrix
from ..core.types import AttitudeTarget, FlatOutput, RigidBodyState

WORLD_FRAME = 'map'
BODY_FRAME = 'base_link'
JERK_SNAP_JOINT = 'base_link_jerk_snap'
ROTOR_NAMES = ('rotor_1', 'rotor_2', 'rotor_3', 'rotor_4')


class MessageError(ValueError):
    """A message that cannot be used: wrong frame, NaN, wrong layout. Names the field."""


# -- time -------------------------------------------------------------------------------
def time_msg(t_ns: int) -> Time:
    """builtin_interfaces/Time from integer nanoseconds."""
    t_ns = int(t_ns)
    return Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)


def stamp_ns(stamp) -> int:
    """Integer nanoseconds of a builtin_interfaces/Time."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_s(t_ns: int) -> float:
    """The one float conversion of a time used everywhere (offline runner included)."""
    return t_ns / 1e9


# -- small pieces -----------------------------------------------------------------------
def _vec(v) -> Vector3:
    return Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _arr(v, name: str) -> np.ndarray:
    a = np.array([v.x, v.y, v.z], dtype=float)
    if not np.all(np.isfinite(a)):
        raise MessageError(f'{name} must be finite, got {a.tolist()}')
    return a


def _quat_msg(q_xyzw) -> Quaternion:
    return Quaternion(x=float(q_xyzw[0]), y=float(q_xyzw[1]), z=float(q_xyzw[2]),
                      w=float(q_xyzw[3]))


def _R_from_quat_msg(q, name: str) -> np.ndarray:
    """R_enu_flu from a geometry_msgs quaternion (normalised; zero/NaN rejected)."""
    qa = np.array([q.x, q.y, q.z, q.w], dtype=float)
    n = float(np.linalg.norm(qa))
    if not np.all(np.isfinite(qa)) or n < 1e-6:
        raise MessageError(f'{name} must be a finite non-zero quaternion, got {qa.tolist()}')
    if abs(n - 1.0) > 1e-3:
        raise MessageError(f'{name} is not a unit quaternion (norm {n:.6f})')
    return matrix_from_quat_xyzw(qa)


def check_frame(header, expected: str, name: str) -> None:
    if header.frame_id != expected:
        raise MessageError(f'{name}.header.frame_id must be {expected!r}, got {header.frame_id!r}')


def yaw_quat_enu(yaw_enu: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(0.5 * yaw_enu), w=math.cos(0.5 * yaw_enu))


def yaw_from_quat_enu(q) -> float:
    """Heading (rotation about +z ENU) of an orientation, rad."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


# -- odometry ---------------------------------------------------------------------------
def odom_from_state(state: RigidBodyState, t_ns: int, frame_id: str = WORLD_FRAME,
                    child_frame_id: str = BODY_FRAME) -> Odometry:
    """nav_msgs/Odometry (ENU/FLU) of a core state (NED/FRD)."""
    msg = Odometry()
    msg.header.stamp = time_msg(t_ns)
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    b = frames.enu_from_ned(state.b)
    msg.pose.pose.position = Point(x=float(b[0]), y=float(b[1]), z=float(b[2]))
    R_enu_flu = frames.R_enu_flu_from_R_ned_frd(state.R)
    msg.pose.pose.orientation = _quat_msg(quat_xyzw_from_matrix(R_enu_flu))
    msg.twist.twist.linear = _vec(frames.flu_from_frd(state.R.T @ state.v))
    msg.twist.twist.angular = _vec(frames.flu_from_frd(state.Omega))
    return msg


def state_from_odom(msg: Odometry, frame_id: str = WORLD_FRAME,
                    child_frame_id: str = BODY_FRAME) -> RigidBodyState:
    """Core state (NED/FRD) from nav_msgs/Odometry; rejects wrong frames and NaN."""
    check_frame(msg.header, frame_id, 'odom')
    if msg.child_frame_id != child_frame_id:
        raise MessageError(f'odom.child_frame_id must be {child_frame_id!r}, '
                           f'got {msg.child_frame_id!r}')
    p = msg.pose.pose.position
    b_enu = np.array([p.x, p.y, p.z], dtype=float)
    if not np.all(np.isfinite(b_enu)):
        raise MessageError(f'odom.pose.position must be finite, got {b_enu.tolist()}')
    R_ned_frd = frames.R_ned_frd_from_R_enu_flu(
        _R_from_quat_msg(msg.pose.pose.orientation, 'odom.pose.orientation'))
    nu_frd = frames.frd_from_flu(_arr(msg.twist.twist.linear, 'odom.twist.linear'))
    Omega = frames.frd_from_flu(_arr(msg.twist.twist.angular, 'odom.twist.angular'))
    return RigidBodyState(R=R_ned_frd, b=frames.ned_from_enu(b_enu), v=R_ned_frd @ nu_frd,
                          Omega=Omega, t=ns_to_s(stamp_ns(msg.header.stamp)))


# -- reference --------------------------------------------------------------------------
def reference_msg(ref: FlatOutput, t_ns: int, frame_id: str = WORLD_FRAME):
    """trajectory_msgs/MultiDOFJointTrajectory of a reference sample (heading required)."""
    if ref.yaw is None:
        raise MessageError('reference.yaw must be set (use closed_loop.with_heading)')
    msg = MultiDOFJointTrajectory()
    msg.header.stamp = time_msg(t_ns)
    msg.header.frame_id = frame_id
    msg.joint_names = [BODY_FRAME, JERK_SNAP_JOINT]
    yaw_enu = frames.yaw_enu_from_yaw_ned(ref.yaw)
    b = frames.enu_from_ned(ref.b)
    pt = MultiDOFJointTrajectoryPoint()
    pt.transforms = [Transform(translation=_vec(b), rotation=yaw_quat_enu(yaw_enu)),
                     Transform()]
    # ENU yaw = π/2 − NED yaw: rates change sign.
    pt.velocities = [Twist(linear=_vec(frames.enu_from_ned(ref.v)),
                           angular=Vector3(z=-float(ref.yaw_rate))),
                     Twist(linear=_vec(frames.enu_from_ned(ref.j)))]
    pt.accelerations = [Twist(linear=_vec(frames.enu_from_ned(ref.a)),
                              angular=Vector3(z=-float(ref.yaw_acc))),
                        Twist(linear=_vec(frames.enu_from_ned(ref.s)))]
    pt.time_from_start = Duration()
    msg.points = [pt]
    return msg


def flat_from_reference(msg, frame_id: str = WORLD_FRAME) -> FlatOutput:
    """FlatOutput (NED) from a ``reference`` message."""
    check_frame(msg.header, frame_id, 'reference')
    if len(msg.points) != 1 or len(msg.points[0].transforms) != 2 or \
            list(msg.joint_names) != [BODY_FRAME, JERK_SNAP_JOINT]:
        raise MessageError('reference must hold one point with joints '
                           f'[{BODY_FRAME!r}, {JERK_SNAP_JOINT!r}]')
    pt = msg.points[0]
    tr = pt.transforms[0]
    yaw_enu = yaw_from_quat_enu(tr.rotation)
    return FlatOutput(
        t=ns_to_s(stamp_ns(msg.header.stamp)),
        b=frames.ned_from_enu(_arr(tr.translation, 'reference.position')),
        v=frames.ned_from_enu(_arr(pt.velocities[0].linear, 'reference.velocity')),
        a=frames.ned_from_enu(_arr(pt.accelerations[0].linear, 'reference.acceleration')),
        j=frames.ned_from_enu(_arr(pt.velocities[1].linear, 'reference.jerk')),
        s=frames.ned_from_enu(_arr(pt.accelerations[1].linear, 'reference.snap')),
        yaw=frames.yaw_ned_from_yaw_enu(yaw_enu),
        yaw_rate=-float(pt.velocities[0].angular.z),
        yaw_acc=-float(pt.accelerations[0].angular.z))


# -- attitude target --------------------------------------------------------------------
def attitude_target_msg(target: AttitudeTarget, b_d_ned, mass: float, t_ns: int,
                        frame_id: str = WORLD_FRAME):
    msg = MultiDOFJointTrajectory()
    msg.header.stamp = time_msg(t_ns)
    msg.header.frame_id = frame_id
    msg.joint_names = [BODY_FRAME]
    pt = MultiDOFJointTrajectoryPoint()
    R_enu_flu = frames.R_enu_flu_from_R_ned_frd(target.R_d)
    pt.transforms = [Transform(translation=_vec(frames.enu_from_ned(b_d_ned)),
                               rotation=_quat_msg(quat_xyzw_from_matrix(R_enu_flu)))]
    pt.velocities = [Twist(angular=_vec(frames.flu_from_frd(target.Omega_d)))]
    pt.accelerations = [Twist(linear=_vec(frames.enu_from_ned(target.phi_c / mass)),
                              angular=_vec(frames.flu_from_frd(target.dOmega_d)))]
    msg.points = [pt]
    return msg


def target_from_attitude_msg(msg, mass: float, frame_id: str = WORLD_FRAME) -> AttitudeTarget:
    """AttitudeTarget (NED/FRD) from an ``attitude_target`` message. ``f`` is left 0:
    the attitude stage computes it from φ̄_c and its own R (eq. 18)."""
    check_frame(msg.header, frame_id, 'attitude_target')
    if len(msg.points) != 1 or len(msg.points[0].transforms) != 1:
        raise MessageError('attitude_target must hold one point with one joint')
    pt = msg.points[0]
    R_d = frames.R_ned_frd_from_R_enu_flu(
        _R_from_quat_msg(pt.transforms[0].rotation, 'attitude_target.rotation'))
    return AttitudeTarget(
        R_d=R_d,
        Omega_d=frames.frd_from_flu(_arr(pt.velocities[0].angular, 'attitude_target.Omega_d')),
        dOmega_d=frames.frd_from_flu(_arr(pt.accelerations[0].angular,
                                          'attitude_target.dOmega_d')),
        phi_c=mass * frames.ned_from_enu(_arr(pt.accelerations[0].linear,
                                              'attitude_target.phi_c')),
        f=0.0, t=ns_to_s(stamp_ns(msg.header.stamp)))


# -- wrench and rotors --------------------------------------------------------------------
def wrench_msg(f: float, tau_frd, t_ns: int, frame_id: str = BODY_FRAME) -> WrenchStamped:
    msg = WrenchStamped()
    msg.header.stamp = time_msg(t_ns)
    msg.header.frame_id = frame_id
    msg.wrench.force = Vector3(z=float(f))
    msg.wrench.torque = _vec(frames.flu_from_frd(tau_frd))
    return msg


def wrench_from_msg(msg: WrenchStamped, frame_id: str = BODY_FRAME):
    """(f, τ_frd) from wrench_cmd."""
    check_frame(msg.header, frame_id, 'wrench_cmd')
    force = _arr(msg.wrench.force, 'wrench_cmd.force')
    return float(force[2]), frames.frd_from_flu(_arr(msg.wrench.torque, 'wrench_cmd.torque'))


def rotor_msg(omega, t_ns: int, thrust=None) -> JointState:
    msg = JointState()
    msg.header.stamp = time_msg(t_ns)
    msg.name = list(ROTOR_NAMES)
    msg.velocity = [float(w) for w in omega]
    if thrust is not None:
        msg.effort = [float(x) for x in thrust]
    return msg


def rotor_speeds_from_msg(msg: JointState) -> np.ndarray:
    """ω̄ (4,) in rotor order from rotor_cmd (names may come in any order)."""
    if sorted(msg.name) != sorted(ROTOR_NAMES) or len(msg.velocity) != len(msg.name):
        raise MessageError(f'rotor_cmd must name {list(ROTOR_NAMES)} with one velocity each, '
                           f'got names {list(msg.name)} and {len(msg.velocity)} velocities')
    by_name = dict(zip(msg.name, msg.velocity))
    w = np.array([by_name[n] for n in ROTOR_NAMES], dtype=float)
    if not np.all(np.isfinite(w)) or np.any(w < 0.0):
        raise MessageError(f'rotor_cmd.velocity must be finite and >= 0, got {w.tolist()}')
    return w


# -- paths ------------------------------------------------------------------------------
def path_msg(points_ned, t_ns_list=None, yaws_ned=None, stamp_ns_=0,
             frame_id: str = WORLD_FRAME) -> Path:
    """nav_msgs/Path (ENU) from NED points; per-pose stamps and headings optional."""
    msg = Path()
    msg.header.stamp = time_msg(stamp_ns_)
    msg.header.frame_id = frame_id
    for i, p in enumerate(np.asarray(points_ned, dtype=float)):
        ps = PoseStamped()
        ps.header.frame_id = frame_id
        ps.header.stamp = time_msg(0 if t_ns_list is None else t_ns_list[i])
        e = frames.enu_from_ned(p)
        ps.pose = Pose(position=Point(x=float(e[0]), y=float(e[1]), z=float(e[2])))
        yaw_enu = 0.0 if yaws_ned is None else frames.yaw_enu_from_yaw_ned(yaws_ned[i])
        ps.pose.orientation = yaw_quat_enu(yaw_enu)
        msg.poses.append(ps)
    return msg


def waypoints_from_path(msg: Path, frame_id: str = WORLD_FRAME):
    """(points_ned (n,3), times_s (n,) or None, yaws_ned (n,) or None) from a Path.

    All-zero stamps mean "allocate times". A pose with identity orientation everywhere
    means "no heading". Structural problems raise MessageError naming the pose; the
    trajectory builder checks ordering and duplicates.
    """
    check_frame(msg.header, frame_id, 'waypoints')
    if len(msg.poses) == 0:
        raise MessageError('waypoints: the Path is empty')
    pts, ts, yaws = [], [], []
    all_identity = True
    for i, ps in enumerate(msg.poses):
        if ps.header.frame_id not in ('', frame_id):
            raise MessageError(f'waypoints.poses[{i}].header.frame_id must be {frame_id!r}, '
                               f'got {ps.header.frame_id!r}')
        p = ps.pose.position
        e = np.array([p.x, p.y, p.z], dtype=float)
        if not np.all(np.isfinite(e)):
            raise MessageError(f'waypoints.poses[{i}].position must be finite, got {e.tolist()}')
        q = ps.pose.orientation
        qa = np.array([q.x, q.y, q.z, q.w], dtype=float)
        if not np.all(np.isfinite(qa)):
            raise MessageError(f'waypoints.poses[{i}].orientation must be finite')
        if np.linalg.norm(qa) < 1e-6:
            qa = np.array([0.0, 0.0, 0.0, 1.0])  # all-zero quaternion: "no orientation"
        if not np.allclose(qa, [0.0, 0.0, 0.0, 1.0]):
            all_identity = False
        pts.append(frames.ned_from_enu(e))
        ts.append(stamp_ns(ps.header.stamp))
        yaws.append(frames.yaw_ned_from_yaw_enu(yaw_from_quat_enu(q)))
    times = None if all(t == 0 for t in ts) else np.array([ns_to_s(t) for t in ts])
    return np.array(pts), times, (None if all_identity else np.unwrap(np.array(yaws)))
