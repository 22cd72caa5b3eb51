"""Messages ↔ core types: the only module that knows both (DESIGN §2–3).

On the wire everything is REP-103/105: the world frame is ENU, body ``base_link`` is FLU.
The world frame's name is the nodes' ``world_frame`` parameter, ``map`` (the default,
:data:`WORLD_FRAME`) or ``odom`` (``core.frames.WORLD_FRAMES``); every builder takes it
as ``frame_id`` and every reader checks it. The core is NED/FRD (``core/frames.py``).
Quaternions in messages are geometry_msgs' (x, y, z, w).

Topic contents (the README's topic table is the reference):

* ``odom`` nav_msgs/Odometry: pose of base_link in the world frame (ENU); twist in
  base_link (FLU), linear = body velocity, angular = body rate (nav_msgs convention:
  twist in child frame).
* ``/tf`` tf2_msgs/TFMessage: one geometry_msgs/TransformStamped per odometry, world
  frame → base_link, the odometry's stamp and pose (:func:`transform_from_odom`).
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
* ``waypoints`` / ``planned_path`` nav_msgs/Path in the world frame (ENU); a waypoint
  pose's own frame_id is the world frame or empty.
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import (Point, Pose, PoseStamped, Quaternion, Transform,
                               TransformStamped, Twist, WrenchStamped)
from nav_msgs.msg import Odometry, Path
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import MultiDOFJointTrajectory, MultiDOFJointTrajectoryPoint
from visualization_msgs.msg import Marker, MarkerArray

from ...core import frames
from ...core.so3 import quat_wxyz_from_elements, unit_quat_wxyz
from ...core.types import AttitudeTarget, FlatOutput, RigidBodyState

WORLD_FRAME = frames.WORLD_FRAMES[0]   # 'map', the default world_frame
BODY_FRAME = frames.BODY_FRAME
JERK_SNAP_JOINT = 'base_link_jerk_snap'
ROTOR_NAMES = ('rotor_1', 'rotor_2', 'rotor_3', 'rotor_4')


class MessageError(ValueError):
    """A message that cannot be used: wrong frame, NaN, wrong layout. Names the field."""


# The message classes the builders below instantiate. ``cdr.VIEWS`` has the same names
# with light stand-ins, so that a builder fills a view that ``cdr`` packs into bytes.
ROS_TYPES = SimpleNamespace(Odometry=Odometry, MultiDOFJointTrajectory=MultiDOFJointTrajectory,
                            MultiDOFJointTrajectoryPoint=MultiDOFJointTrajectoryPoint,
                            Transform=Transform, Twist=Twist, WrenchStamped=WrenchStamped,
                            JointState=JointState)


# -- time -------------------------------------------------------------------------------
def time_msg(t_ns: int) -> Time:
    """builtin_interfaces/Time from integer nanoseconds."""
    sec, nanosec = divmod(int(t_ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def _set_stamp(header, t_ns: int) -> None:
    header.stamp.sec, header.stamp.nanosec = divmod(int(t_ns), 1_000_000_000)


def stamp_ns(stamp) -> int:
    """Integer nanoseconds of a builtin_interfaces/Time."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_s(t_ns: int) -> float:
    """The one float conversion of a time used everywhere (offline runner included)."""
    return t_ns / 1e9


# -- small pieces -----------------------------------------------------------------------
# The per-message paths below work on Python floats, not numpy: a 3-vector costs ~0.3 µs
# as floats and several µs as an array operation (measured, docs/performance.md "ROS
# graph speed"). The frame maps are sign changes and swaps, so they are exact; the
# quaternion and matrix formulas are those of core/so3.py, element by element
# (test_conversions_fast.py checks them against core/frames.py and core/so3.py).
def _floats3(v) -> list:
    return v.tolist() if isinstance(v, np.ndarray) else [float(v[0]), float(v[1]), float(v[2])]


def _set_vec(msg_vec, x: float, y: float, z: float) -> None:
    msg_vec.x, msg_vec.y, msg_vec.z = x, y, z


def _finite3(v, name: str) -> tuple:
    """(x, y, z) floats of a Vector3/Point, or MessageError naming the field."""
    x, y, z = v.x, v.y, v.z
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise MessageError(f'{name} must be finite, got {[x, y, z]}')
    return x, y, z


def _set_quat_from_R_ned_frd(msg_q, R_ned_frd) -> None:
    """Orientation of ``R_enu_flu = A R B`` (frames.R_enu_flu_from_R_ned_frd) as the
    w ≥ 0 quaternion of so3.quat_wxyz_from_matrix, into a geometry_msgs Quaternion."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R_ned_frd.tolist()
    w, x, y, z = quat_wxyz_from_elements(r10, -r11, -r12, r00, -r01, -r02, -r20, r21, r22)
    msg_q.x, msg_q.y, msg_q.z, msg_q.w = x, y, z, w


def _unit_quat(q, name: str) -> tuple:
    """(w, x, y, z) of a geometry_msgs Quaternion by the one rule (so3.unit_quat_wxyz:
    normalised within 1 % of unit norm; zero, NaN or farther off: MessageError)."""
    try:
        return unit_quat_wxyz(q.w, q.x, q.y, q.z, name)
    except ValueError as exc:
        raise MessageError(str(exc)) from None


def _R_ned_frd_from_quat_msg(q, name: str) -> list:
    """R_ned_frd (rows, floats) of a geometry_msgs ENU/FLU quaternion: the one rule
    (:func:`_unit_quat`), so3's matrix_from_quat_wxyz, then ``A R B``."""
    _unit_quat(q, name)
    # from the components as sent, s = 2/|q|² (the normalisation): bit for bit so3's
    # matrix_from_quat_xyzw (test_conversions_fast.py)
    x, y, z, w = q.x, q.y, q.z, q.w
    s = 2.0 / (w * w + x * x + y * y + z * z)
    # R_enu_flu, row by row (so3.matrix_from_quat_wxyz) ...
    e00, e01, e02 = 1.0 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)
    e10, e11, e12 = s * (x * y + w * z), 1.0 - s * (x * x + z * z), s * (y * z - w * x)
    e20, e21, e22 = s * (x * z - w * y), s * (y * z + w * x), 1.0 - s * (x * x + y * y)
    # ... then A R B: rows 0 and 1 swapped, row 2 negated, columns 1 and 2 negated.
    return [[e10, -e11, -e12], [e00, -e01, -e02], [-e20, e21, e22]]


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
                    child_frame_id: str = BODY_FRAME, types=ROS_TYPES) -> Odometry:
    """nav_msgs/Odometry (ENU/FLU) of a core state (NED/FRD)."""
    msg = types.Odometry()
    _set_stamp(msg.header, t_ns)
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    pose = msg.pose.pose
    b0, b1, b2 = _floats3(state.b)
    _set_vec(pose.position, b1, b0, -b2)                      # enu_from_ned
    R = np.asarray(state.R, dtype=float)
    _set_quat_from_R_ned_frd(pose.orientation, R)
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
    v0, v1, v2 = _floats3(state.v)
    twist = msg.twist.twist
    # ν = Rᵀ v (FRD), sent FLU
    _set_vec(twist.linear, r00 * v0 + r10 * v1 + r20 * v2,
             -(r01 * v0 + r11 * v1 + r21 * v2), -(r02 * v0 + r12 * v1 + r22 * v2))
    w0, w1, w2 = _floats3(state.Omega)
    _set_vec(twist.angular, w0, -w1, -w2)                      # flu_from_frd
    return msg


def state_from_odom(msg: Odometry, frame_id: str = WORLD_FRAME,
                    child_frame_id: str = BODY_FRAME) -> RigidBodyState:
    """Core state (NED/FRD) from nav_msgs/Odometry; rejects wrong frames and NaN."""
    check_frame(msg.header, frame_id, 'odom')
    if msg.child_frame_id != child_frame_id:
        raise MessageError(f'odom.child_frame_id must be {child_frame_id!r}, '
                           f'got {msg.child_frame_id!r}')
    pose, twist = msg.pose.pose, msg.twist.twist
    px, py, pz = _finite3(pose.position, 'odom.pose.position')
    R = _R_ned_frd_from_quat_msg(pose.orientation, 'odom.pose.orientation')
    lx, ly, lz = _finite3(twist.linear, 'odom.twist.linear')
    ax, ay, az = _finite3(twist.angular, 'odom.twist.angular')
    n0, n1, n2 = lx, -ly, -lz                                   # frd_from_flu
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    return RigidBodyState(
        R=np.array(R), b=np.array([py, px, -pz]),
        v=np.array([r00 * n0 + r01 * n1 + r02 * n2, r10 * n0 + r11 * n1 + r12 * n2,
                    r20 * n0 + r21 * n1 + r22 * n2]),              # v = R ν
        Omega=np.array([ax, -ay, -az]), t=ns_to_s(stamp_ns(msg.header.stamp)))


def transform_from_odom(msg, prefix: str = '') -> TransformStamped:
    """geometry_msgs/TransformStamped of an odometry (message or ``wire/cdr`` view): the
    transform header.frame_id (the world frame, ENU) → child_frame_id (base_link, FLU),
    stamped like the odometry, translation = pose position, rotation = pose orientation
    (what tf2 needs to show base_link where the odometry puts it). The fields are copied,
    not converted: the odometry is already ENU/FLU. ``prefix`` (a fleet vehicle's
    namespace, e.g. ``/uav1``) names the child ``uav1/base_link``, tf2's convention for
    several robots in one tree."""
    tf = TransformStamped()
    tf.header.stamp.sec, tf.header.stamp.nanosec = msg.header.stamp.sec, msg.header.stamp.nanosec
    tf.header.frame_id = msg.header.frame_id
    prefix = prefix.strip('/')
    tf.child_frame_id = f'{prefix}/{msg.child_frame_id}' if prefix else msg.child_frame_id
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    _set_vec(tf.transform.translation, p.x, p.y, p.z)
    r = tf.transform.rotation
    r.x, r.y, r.z, r.w = q.x, q.y, q.z, q.w
    return tf


# -- reference --------------------------------------------------------------------------
def reference_msg(ref: FlatOutput, t_ns: int, frame_id: str = WORLD_FRAME, types=ROS_TYPES):
    """trajectory_msgs/MultiDOFJointTrajectory of a reference sample (heading required)."""
    if ref.yaw is None:
        raise MessageError('reference.yaw must be set (use core.types.with_heading)')
    msg = types.MultiDOFJointTrajectory()
    _set_stamp(msg.header, t_ns)
    msg.header.frame_id = frame_id
    msg.joint_names = [BODY_FRAME, JERK_SNAP_JOINT]
    yaw_enu = frames.yaw_enu_from_yaw_ned(ref.yaw)
    pt = types.MultiDOFJointTrajectoryPoint()
    tf = types.Transform()
    b0, b1, b2 = _floats3(ref.b)
    _set_vec(tf.translation, b1, b0, -b2)
    tf.rotation.z, tf.rotation.w = math.sin(0.5 * yaw_enu), math.cos(0.5 * yaw_enu)
    pt.transforms = [tf, types.Transform()]
    vel, jerk, acc, snap = types.Twist(), types.Twist(), types.Twist(), types.Twist()
    for tw, v in ((vel, ref.v), (jerk, ref.j), (acc, ref.a), (snap, ref.s)):
        x, y, z = _floats3(v)
        _set_vec(tw.linear, y, x, -z)                          # enu_from_ned
    # ENU yaw = π/2 − NED yaw: rates change sign.
    vel.angular.z = -float(ref.yaw_rate)
    acc.angular.z = -float(ref.yaw_acc)
    pt.velocities = [vel, jerk]
    pt.accelerations = [acc, snap]
    msg.points = [pt]
    return msg


def _ned3(v, name: str) -> np.ndarray:
    """NED array of an ENU Vector3 message field (ned_from_enu), finite-checked."""
    x, y, z = _finite3(v, name)
    return np.array([y, x, -z])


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
        b=_ned3(tr.translation, 'reference.position'),
        v=_ned3(pt.velocities[0].linear, 'reference.velocity'),
        a=_ned3(pt.accelerations[0].linear, 'reference.acceleration'),
        j=_ned3(pt.velocities[1].linear, 'reference.jerk'),
        s=_ned3(pt.accelerations[1].linear, 'reference.snap'),
        yaw=frames.yaw_ned_from_yaw_enu(yaw_enu),
        yaw_rate=-float(pt.velocities[0].angular.z),
        yaw_acc=-float(pt.accelerations[0].angular.z))


# -- attitude target --------------------------------------------------------------------
def attitude_target_msg(target: AttitudeTarget, b_d_ned, mass: float, t_ns: int,
                        frame_id: str = WORLD_FRAME, types=ROS_TYPES):
    msg = types.MultiDOFJointTrajectory()
    _set_stamp(msg.header, t_ns)
    msg.header.frame_id = frame_id
    msg.joint_names = [BODY_FRAME]
    pt = types.MultiDOFJointTrajectoryPoint()
    tf = types.Transform()
    b0, b1, b2 = _floats3(b_d_ned)
    _set_vec(tf.translation, b1, b0, -b2)
    _set_quat_from_R_ned_frd(tf.rotation, np.asarray(target.R_d, dtype=float))
    pt.transforms = [tf]
    vel, acc = types.Twist(), types.Twist()
    w0, w1, w2 = _floats3(target.Omega_d)
    _set_vec(vel.angular, w0, -w1, -w2)                        # flu_from_frd
    a0, a1, a2 = _floats3(target.phi_c / mass)
    _set_vec(acc.linear, a1, a0, -a2)                          # enu_from_ned
    d0, d1, d2 = _floats3(target.dOmega_d)
    _set_vec(acc.angular, d0, -d1, -d2)
    pt.velocities = [vel]
    pt.accelerations = [acc]
    msg.points = [pt]
    return msg


def target_from_attitude_msg(msg, mass: float, frame_id: str = WORLD_FRAME) -> AttitudeTarget:
    """AttitudeTarget (NED/FRD) from an ``attitude_target`` message. ``f`` is left 0:
    the attitude stage computes it from φ̄_c and its own R (eq. 18)."""
    check_frame(msg.header, frame_id, 'attitude_target')
    if len(msg.points) != 1 or len(msg.points[0].transforms) != 1:
        raise MessageError('attitude_target must hold one point with one joint')
    pt = msg.points[0]
    R_d = _R_ned_frd_from_quat_msg(pt.transforms[0].rotation, 'attitude_target.rotation')
    wx, wy, wz = _finite3(pt.velocities[0].angular, 'attitude_target.Omega_d')
    dx, dy, dz = _finite3(pt.accelerations[0].angular, 'attitude_target.dOmega_d')
    return AttitudeTarget(
        R_d=np.array(R_d),
        Omega_d=np.array([wx, -wy, -wz]),
        dOmega_d=np.array([dx, -dy, -dz]),
        phi_c=mass * _ned3(pt.accelerations[0].linear, 'attitude_target.phi_c'),
        f=0.0, t=ns_to_s(stamp_ns(msg.header.stamp)))


# -- wrench and rotors --------------------------------------------------------------------
def wrench_msg(f: float, tau_frd, t_ns: int, frame_id: str = BODY_FRAME,
               types=ROS_TYPES) -> WrenchStamped:
    msg = types.WrenchStamped()
    _set_stamp(msg.header, t_ns)
    msg.header.frame_id = frame_id
    msg.wrench.force.z = float(f)
    t0, t1, t2 = _floats3(tau_frd)
    _set_vec(msg.wrench.torque, t0, -t1, -t2)                   # flu_from_frd
    return msg


def wrench_from_msg(msg: WrenchStamped, frame_id: str = BODY_FRAME):
    """(f, τ_frd) from wrench_cmd."""
    check_frame(msg.header, frame_id, 'wrench_cmd')
    _, _, fz = _finite3(msg.wrench.force, 'wrench_cmd.force')
    tx, ty, tz = _finite3(msg.wrench.torque, 'wrench_cmd.torque')
    return fz, np.array([tx, -ty, -tz])


def rotor_msg(omega, t_ns: int, thrust=None, types=ROS_TYPES) -> JointState:
    msg = types.JointState()
    _set_stamp(msg.header, t_ns)
    msg.name = list(ROTOR_NAMES)
    msg.velocity = omega.tolist() if isinstance(omega, np.ndarray) else [float(w) for w in omega]
    if thrust is not None:
        msg.effort = (thrust.tolist() if isinstance(thrust, np.ndarray)
                      else [float(x) for x in thrust])
    return msg


def rotor_speeds_from_msg(msg: JointState) -> np.ndarray:
    """ω̄ (4,) in rotor order from rotor_cmd (names may come in any order)."""
    names, vel = list(msg.name), msg.velocity
    if len(vel) != len(names) or sorted(names) != sorted(ROTOR_NAMES):
        raise MessageError(f'rotor_cmd must name {list(ROTOR_NAMES)} with one velocity each, '
                           f'got names {names} and {len(vel)} velocities')
    if tuple(names) == ROTOR_NAMES:
        w = list(vel)
    else:
        by_name = dict(zip(names, vel))
        w = [by_name[n] for n in ROTOR_NAMES]
    if not all(math.isfinite(x) and x >= 0.0 for x in w):
        raise MessageError(f'rotor_cmd.velocity must be finite and >= 0, got {w}')
    return np.array(w, dtype=float)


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


def waypoint_markers(points_ned, frame_id: str = WORLD_FRAME) -> MarkerArray:
    """visualization_msgs/MarkerArray: a green 0.1 m sphere at each NED waypoint (ENU)."""
    markers = MarkerArray()
    for i, p in enumerate(np.asarray(points_ned, dtype=float).reshape(-1, 3)):
        m = Marker()
        m.header.frame_id = frame_id
        m.ns, m.id, m.type, m.action = 'waypoints', i, Marker.SPHERE, Marker.ADD
        e = frames.enu_from_ned(p)
        m.pose.position.x, m.pose.position.y, m.pose.position.z = map(float, e)
        m.pose.orientation.w = 1.0
        m.scale.x = m.scale.y = m.scale.z = 0.1
        m.color.g, m.color.a = 1.0, 1.0
        markers.markers.append(m)
    return markers


def waypoints_from_path(msg: Path, frame_id: str = WORLD_FRAME):
    """(points_ned (n,3), times_s (n,) or None, yaws_ned (n,) or None) from a Path.

    All-zero stamps mean "allocate times". A pose with identity orientation everywhere
    means "no heading". Orientations follow the one quaternion rule (:func:`_unit_quat`:
    within 1 % of unit norm they are normalised, otherwise — zero included — the pose is
    rejected). Structural problems raise MessageError naming the pose; the planner checks
    ordering, duplicates and bounds.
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
        w, x, y, z = _unit_quat(ps.pose.orientation, f'waypoints.poses[{i}].orientation')
        if not np.allclose([x, y, z, w], [0.0, 0.0, 0.0, 1.0]):
            all_identity = False
        pts.append(frames.ned_from_enu(e))
        ts.append(stamp_ns(ps.header.stamp))
        yaw_enu = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        yaws.append(frames.yaw_ned_from_yaw_enu(yaw_enu))
    times = None if all(t == 0 for t in ts) else np.array([ns_to_s(t) for t in ts])
    return np.array(pts), times, (None if all_identity else np.unwrap(np.array(yaws)))
