"""ros/cdr.py against rclpy's own (de)serialisation, with random field values.

Decoding: a message built with rclpy and serialised by rclpy decodes to a view whose every
field the chain reads equals the message's. Encoding: our bytes deserialise with rclpy to
exactly the message :mod:`conversions`' builders make. Bad bytes: a clear MessageError.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from geometry_msgs.msg import Transform, Twist, WrenchStamped
from hypothesis import given, settings
from hypothesis import strategies as st
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import MultiDOFJointTrajectory, MultiDOFJointTrajectoryPoint

from quad_geometric_control.core.so3 import exp_so3
from quad_geometric_control.core.types import AttitudeTarget, FlatOutput, RigidBodyState
from quad_geometric_control.ros.wire import cdr
from quad_geometric_control.ros.wire import conversions as cv

F = st.floats(allow_nan=False, allow_infinity=False, width=64)
NAME = st.text(alphabet=st.characters(codec='utf-8', exclude_characters='\x00'), max_size=12)
STAMP = st.tuples(st.integers(-2**31, 2**31 - 1), st.integers(0, 2**32 - 1))
V3 = st.tuples(F, F, F)
SETTINGS = settings(max_examples=60, deadline=None)


def _header(m, stamp, frame):
    m.header.stamp.sec, m.header.stamp.nanosec = stamp
    m.header.frame_id = frame


def _same(a, b):
    return a == b or (math.isnan(a) and math.isnan(b))


def _vec_eq(view, msg, fields='xyz'):
    return all(_same(getattr(view, f), getattr(msg, f)) for f in fields)


def _twist_eq(view, msg):
    return _vec_eq(view.linear, msg.linear) and _vec_eq(view.angular, msg.angular)


@SETTINGS
@given(STAMP, NAME, NAME, st.lists(F, min_size=7, max_size=7), st.lists(F, min_size=6,
                                                                        max_size=6))
def test_odometry_decodes_like_rclpy(stamp, frame, child, pose, twist):
    m = Odometry()
    _header(m, stamp, frame)
    m.child_frame_id = child
    p, q = m.pose.pose.position, m.pose.pose.orientation
    p.x, p.y, p.z, q.x, q.y, q.z, q.w = pose
    t = m.twist.twist
    t.linear.x, t.linear.y, t.linear.z, t.angular.x, t.angular.y, t.angular.z = twist
    m.pose.covariance = np.arange(36, dtype=float)     # skipped, must not shift anything
    m.twist.covariance = -np.arange(36, dtype=float)
    v = cdr.odometry(serialize_message(m))
    assert (v.header.stamp.sec, v.header.stamp.nanosec) == stamp
    assert v.header.frame_id == frame and v.child_frame_id == child
    assert _vec_eq(v.pose.pose.position, p) and _vec_eq(v.pose.pose.orientation, q, 'xyzw')
    assert _twist_eq(v.twist.twist, t)


@SETTINGS
@given(STAMP, NAME, st.lists(st.tuples(STAMP, NAME, st.lists(F, min_size=7, max_size=7)),
                             max_size=4))
def test_path_decodes_like_rclpy(stamp, frame, poses):
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path
    m = Path()
    _header(m, stamp, frame)
    for st_, fr, v in poses:
        ps = PoseStamped()
        _header(ps, st_, fr)
        p, q = ps.pose.position, ps.pose.orientation
        p.x, p.y, p.z, q.x, q.y, q.z, q.w = v
        m.poses.append(ps)
    raw = serialize_message(m)
    assert cdr.path_pose_count(raw) == len(poses)
    view = cdr.path(raw)
    assert (view.header.stamp.sec, view.header.stamp.nanosec) == stamp
    assert view.header.frame_id == frame and len(view.poses) == len(poses)
    for pv, pm in zip(view.poses, m.poses):
        assert (pv.header.stamp.sec, pv.header.stamp.nanosec) == (pm.header.stamp.sec,
                                                                  pm.header.stamp.nanosec)
        assert pv.header.frame_id == pm.header.frame_id
        assert _vec_eq(pv.pose.position, pm.pose.position)
        assert _vec_eq(pv.pose.orientation, pm.pose.orientation, 'xyzw')


@SETTINGS
@given(STAMP, NAME, st.lists(NAME, max_size=3),
       st.lists(st.tuples(st.lists(st.lists(F, min_size=7, max_size=7), max_size=3),
                          st.lists(st.lists(F, min_size=6, max_size=6), max_size=3),
                          st.lists(st.lists(F, min_size=6, max_size=6), max_size=3),
                          STAMP), max_size=3))
def test_trajectory_decodes_like_rclpy(stamp, frame, names, points):
    m = MultiDOFJointTrajectory()
    _header(m, stamp, frame)
    m.joint_names = names
    for tfs, vels, accs, dur in points:
        pt = MultiDOFJointTrajectoryPoint()
        for v in tfs:
            tf = Transform()
            (tf.translation.x, tf.translation.y, tf.translation.z, tf.rotation.x,
             tf.rotation.y, tf.rotation.z, tf.rotation.w) = v
            pt.transforms.append(tf)
        for seq, src in ((pt.velocities, vels), (pt.accelerations, accs)):
            for v in src:
                tw = Twist()
                (tw.linear.x, tw.linear.y, tw.linear.z, tw.angular.x, tw.angular.y,
                 tw.angular.z) = v
                seq.append(tw)
        pt.time_from_start.sec, pt.time_from_start.nanosec = dur
        m.points.append(pt)
    v = cdr.multi_dof_joint_trajectory(serialize_message(m))
    assert (v.header.stamp.sec, v.header.stamp.nanosec) == stamp
    assert v.header.frame_id == frame and v.joint_names == names
    assert len(v.points) == len(m.points)
    for vp, mp in zip(v.points, m.points):
        assert len(vp.transforms) == len(mp.transforms)
        for a, b in zip(vp.transforms, mp.transforms):
            assert _vec_eq(a.translation, b.translation)
            assert _vec_eq(a.rotation, b.rotation, 'xyzw')
        for sa, sb in ((vp.velocities, mp.velocities), (vp.accelerations, mp.accelerations)):
            assert len(sa) == len(sb) and all(_twist_eq(a, b) for a, b in zip(sa, sb))
        assert (vp.time_from_start.sec, vp.time_from_start.nanosec) == (
            mp.time_from_start.sec, mp.time_from_start.nanosec)


@SETTINGS
@given(STAMP, NAME, V3, V3, st.lists(NAME, max_size=5), st.lists(F, max_size=5),
       st.lists(F, max_size=5), st.lists(F, max_size=5))
def test_wrench_and_joint_state_decode_like_rclpy(stamp, frame, force, torque, names, pos,
                                                   vel, eff):
    w = WrenchStamped()
    _header(w, stamp, frame)
    (w.wrench.force.x, w.wrench.force.y, w.wrench.force.z) = force
    (w.wrench.torque.x, w.wrench.torque.y, w.wrench.torque.z) = torque
    v = cdr.wrench_stamped(serialize_message(w))
    assert cv.stamp_ns(v.header.stamp) == cv.stamp_ns(w.header.stamp) and v.header.frame_id == frame
    assert _vec_eq(v.wrench.force, w.wrench.force) and _vec_eq(v.wrench.torque, w.wrench.torque)
    j = JointState()
    _header(j, stamp, frame)
    j.name, j.position, j.velocity, j.effort = names, pos, vel, eff
    v = cdr.joint_state(serialize_message(j))
    assert v.name == names and v.position == pos and v.velocity == vel and v.effort == eff


def _state(rng):
    return RigidBodyState(R=exp_so3(rng.normal(size=3)), b=rng.normal(size=3),
                          v=rng.normal(size=3), Omega=rng.normal(size=3), t=0.0)


@pytest.mark.parametrize('seed', range(20))
def test_encoders_deserialise_to_the_builders_messages(seed):
    rng = np.random.default_rng(seed)
    t_ns = int(rng.integers(0, (2**31 - 1) * 10**9))   # Time.sec is int32
    s = _state(rng)
    ref = FlatOutput(t=0.0, b=rng.normal(size=3), v=rng.normal(size=3), a=rng.normal(size=3),
                     j=rng.normal(size=3), s=rng.normal(size=3), yaw=float(rng.normal()),
                     yaw_rate=float(rng.normal()), yaw_acc=float(rng.normal()))
    tgt = AttitudeTarget(R_d=exp_so3(rng.normal(size=3)), Omega_d=rng.normal(size=3),
                         dOmega_d=rng.normal(size=3), phi_c=rng.normal(size=3), f=1.0, t=0.0)
    b_d, omega, thrust = rng.normal(size=3), rng.uniform(0, 1000, 4), rng.uniform(0, 20, 4)
    f, tau = float(rng.normal()), rng.normal(size=3)
    for ours, msg, typ in (
            (cdr.odom(s, t_ns), cv.odom_from_state(s, t_ns), Odometry),
            (cdr.reference(ref, t_ns), cv.reference_msg(ref, t_ns), MultiDOFJointTrajectory),
            (cdr.attitude_target(tgt, b_d, 4.34, t_ns),
             cv.attitude_target_msg(tgt, b_d, 4.34, t_ns), MultiDOFJointTrajectory),
            (cdr.wrench(f, tau, t_ns), cv.wrench_msg(f, tau, t_ns), WrenchStamped),
            (cdr.rotors(omega, t_ns, thrust), cv.rotor_msg(omega, t_ns, thrust), JointState),
            (cdr.rotors(omega, t_ns), cv.rotor_msg(omega, t_ns), JointState)):
        assert deserialize_message(ours, typ) == msg, typ.__name__
    # and the round trip through our own decoder gives the core values back
    back = cv.state_from_odom(cdr.odometry(cdr.odom(s, t_ns)))
    np.testing.assert_allclose(back.R, s.R, atol=1e-12)
    np.testing.assert_allclose(back.v, s.v, atol=1e-12)


def test_bad_bytes_are_a_clear_error():
    good = cdr.odom(_state(np.random.default_rng(0)), 10**9)
    for raw, what in ((b'', 'not little-endian'), (b'\x00\x00\x00\x00' + good[4:],
                                                    'not little-endian'),
                      (good[:40], 'malformed'), (good[:-300], 'malformed')):
        with pytest.raises(cv.MessageError, match=what):
            cdr.odometry(raw)
    bad = bytearray(cdr.rotors(np.ones(4), 0))
    bad[20:24] = (10**6).to_bytes(4, "little")        # a name count far beyond the buffer
    with pytest.raises(cv.MessageError, match='malformed'):
        cdr.joint_state(bytes(bad))


def _valid_encodings():
    rng = np.random.default_rng(3)
    s = _state(rng)
    ref = FlatOutput(t=0.0, b=np.ones(3), v=np.ones(3), a=np.ones(3), yaw=0.3)
    tgt = AttitudeTarget(R_d=np.eye(3), Omega_d=np.ones(3), dOmega_d=np.ones(3),
                         phi_c=np.ones(3), f=1.0, t=0.0)
    return [(cdr.odometry, cdr.odom(s, 10**9)),
            (cdr.multi_dof_joint_trajectory, cdr.reference(ref, 10**9)),
            (cdr.multi_dof_joint_trajectory, cdr.attitude_target(tgt, np.ones(3), 4.3, 10**9)),
            (cdr.wrench_stamped, cdr.wrench(1.0, np.ones(3), 10**9)),
            (cdr.joint_state, cdr.rotors(np.ones(4), 10**9, np.ones(4)))]


def test_every_truncation_and_every_corrupted_count_is_a_message_error_or_a_view():
    """Past the header too: cut each valid message at every length, and overwrite each
    aligned 32-bit word (lengths and counts among them) with 0 and 2^32 - 1."""
    for decode, good in _valid_encodings():
        for n in range(len(good)):
            with pytest.raises(cv.MessageError):
                decode(good[:n])
        for o in range(4, len(good) - 3, 4):
            for word in (b'\x00\x00\x00\x00', b'\xff\xff\xff\xff'):
                try:
                    decode(good[:o] + word + good[o + 4:])
                except cv.MessageError:
                    pass


@SETTINGS
@given(STAMP, NAME, NAME, st.lists(F, min_size=13, max_size=13), st.lists(NAME, max_size=3),
       st.lists(F, max_size=4), st.lists(F, max_size=4), st.lists(F, max_size=4))
def test_packers_write_what_rclpy_reads(stamp, frame, child, f13, names, pos, vel, eff):
    """pack_* on arbitrary rclpy messages (not only the builders' ones)."""
    o = Odometry()
    _header(o, stamp, frame)
    o.child_frame_id = child
    p, q, t = o.pose.pose.position, o.pose.pose.orientation, o.twist.twist
    (p.x, p.y, p.z, q.x, q.y, q.z, q.w, t.linear.x, t.linear.y, t.linear.z, t.angular.x,
     t.angular.y, t.angular.z) = f13
    assert deserialize_message(cdr.pack_odometry(o), Odometry) == o    # covariances are 0
    j = JointState()
    _header(j, stamp, frame)
    j.name, j.position, j.velocity, j.effort = names, pos, vel, eff
    assert deserialize_message(cdr.pack_joint_state(j), JointState) == j
    w = WrenchStamped()
    _header(w, stamp, child)
    (w.wrench.force.x, w.wrench.force.y, w.wrench.force.z, w.wrench.torque.x,
     w.wrench.torque.y, w.wrench.torque.z) = f13[:6]
    assert deserialize_message(cdr.pack_wrench_stamped(w), WrenchStamped) == w
    m = MultiDOFJointTrajectory()
    _header(m, stamp, frame)
    m.joint_names = names
    pt = MultiDOFJointTrajectoryPoint()
    for _ in range(len(names)):
        tf = Transform()
        tf.translation.x, tf.rotation.w = f13[0], f13[1]
        pt.transforms.append(tf)
        tw = Twist()
        tw.angular.z = f13[2]
        pt.velocities.append(tw)
    pt.time_from_start.sec, pt.time_from_start.nanosec = stamp
    m.points = [pt, MultiDOFJointTrajectoryPoint()]
    assert deserialize_message(cdr.pack_multi_dof_joint_trajectory(m),
                               MultiDOFJointTrajectory) == m


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=800))
def test_random_bytes_never_raise_anything_but_message_error(raw):
    for decode in cdr.DECODERS.values():
        try:
            decode(b'\x00\x01\x00\x00' + raw)
        except cv.MessageError:
            pass


@pytest.mark.parametrize('seed', range(10))
def test_the_view_remembered_for_packed_bytes_is_what_decoding_gives(seed):
    """A decoder hands back the view of the bytes object it packed or decoded last (a
    composed process's stages share one message): converted, it is exactly what a fresh
    decode of equal bytes gives."""
    rng = np.random.default_rng(seed)
    t_ns = int(rng.integers(0, 10**12))
    s = _state(rng)
    ref = FlatOutput(t=0.0, b=rng.normal(size=3), v=rng.normal(size=3), a=rng.normal(size=3),
                     j=rng.normal(size=3), s=rng.normal(size=3), yaw=float(rng.normal()))
    tgt = AttitudeTarget(R_d=exp_so3(rng.normal(size=3)), Omega_d=rng.normal(size=3),
                         dOmega_d=rng.normal(size=3), phi_c=rng.normal(size=3), f=1.0, t=0.0)
    cases = (
        (cdr.odom(s, t_ns), cdr.odometry, cv.state_from_odom),
        (cdr.reference(ref, t_ns), cdr.multi_dof_joint_trajectory, cv.flat_from_reference),
        (cdr.attitude_target(tgt, rng.normal(size=3), 4.34, t_ns), cdr.multi_dof_joint_trajectory,
         lambda m: cv.target_from_attitude_msg(m, 4.34)),
        (cdr.wrench(float(rng.normal()), rng.normal(size=3), t_ns), cdr.wrench_stamped,
         cv.wrench_from_msg),
        (cdr.rotors(rng.uniform(0, 1000, 4), t_ns), cdr.joint_state, cv.rotor_speeds_from_msg))
    for raw, decode, convert in cases:
        remembered = decode(raw)               # the view it was packed from
        assert decode(raw) is remembered
        fresh = decode(bytes(bytearray(raw)))  # equal bytes, another object: decoded
        assert fresh is not remembered
        a, b = convert(remembered), convert(fresh)
        for x, y in zip(a if isinstance(a, tuple) else [a], b if isinstance(b, tuple) else [b]):
            if hasattr(x, '__dataclass_fields__'):
                for k in x.__dataclass_fields__:
                    np.testing.assert_array_equal(getattr(x, k), getattr(y, k), err_msg=k)
            else:
                np.testing.assert_array_equal(x, y)
