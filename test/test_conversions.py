"""Frames on the wire: ENU/FLU messages ↔ NED/FRD core, round trips and known values."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from quad_geometric_control.core import frames
from quad_geometric_control.core.types import AttitudeTarget, FlatOutput, RigidBodyState
from quad_geometric_control.ros.wire import conversions as cv


def _random_state(rng):
    R = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
    return RigidBodyState(R=R, b=rng.normal(size=3), v=rng.normal(size=3),
                          Omega=rng.normal(size=3), t=0.37)


def test_known_pose_ned_to_enu():
    # vehicle 2 m north, 1 m east, 3 m up, nose pointing east, level
    R_ned_frd = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # yaw +90° NED
    st = RigidBodyState(R=R_ned_frd, b=np.array([2.0, 1.0, -3.0]), v=np.array([0.0, 1.0, 0.0]),
                        Omega=np.array([0.0, 0.0, 0.5]), t=1.0)
    msg = cv.odom_from_state(st, 1_000_000_000)
    p = msg.pose.pose.position
    assert (p.x, p.y, p.z) == (1.0, 2.0, 3.0)          # ENU: east, north, up
    yaw_enu = cv.yaw_from_quat_enu(msg.pose.pose.orientation)
    assert yaw_enu == pytest.approx(0.0, abs=1e-12)      # nose east = ENU yaw 0
    tw = msg.twist.twist
    assert tw.linear.x == pytest.approx(1.0)             # flying forward (nose east, v east)
    assert tw.angular.z == pytest.approx(-0.5)           # yaw rate: FRD +z down → FLU −
    assert msg.header.frame_id == 'map' and msg.child_frame_id == 'base_link'


def test_odom_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(200):
        st = _random_state(rng)
        back = cv.state_from_odom(cv.odom_from_state(st, 370_000_000))
        np.testing.assert_allclose(back.R, st.R, atol=1e-14)
        np.testing.assert_allclose(back.b, st.b, atol=1e-15)
        np.testing.assert_allclose(back.v, st.v, atol=1e-14)
        np.testing.assert_allclose(back.Omega, st.Omega, atol=1e-15)
        assert back.t == 0.37


def test_reference_and_target_round_trip():
    rng = np.random.default_rng(2)
    ref = FlatOutput(t=0.5, b=rng.normal(size=3), v=rng.normal(size=3), a=rng.normal(size=3),
                     j=rng.normal(size=3), s=rng.normal(size=3), yaw=0.3, yaw_rate=0.2,
                     yaw_acc=-0.1)
    back = cv.flat_from_reference(cv.reference_msg(ref, 500_000_000))
    for k in ('b', 'v', 'a', 'j', 's'):
        np.testing.assert_allclose(getattr(back, k), getattr(ref, k), atol=1e-15)
    assert back.yaw == pytest.approx(0.3, abs=1e-14)
    assert back.yaw_rate == pytest.approx(0.2) and back.yaw_acc == pytest.approx(-0.1)
    R_d = Rotation.random(random_state=3).as_matrix()
    tg = AttitudeTarget(R_d=R_d, Omega_d=rng.normal(size=3), dOmega_d=rng.normal(size=3),
                        phi_c=rng.normal(size=3) * 10, f=40.0)
    tb = cv.target_from_attitude_msg(cv.attitude_target_msg(tg, ref.b, 4.34, 1), 4.34)
    np.testing.assert_allclose(tb.R_d, R_d, atol=1e-14)
    np.testing.assert_allclose(tb.Omega_d, tg.Omega_d, atol=1e-15)
    np.testing.assert_allclose(tb.dOmega_d, tg.dOmega_d, atol=1e-15)
    np.testing.assert_allclose(tb.phi_c, tg.phi_c, rtol=1e-15, atol=1e-13)


def test_wrench_rotor_path_round_trip():
    f, tau = cv.wrench_from_msg(cv.wrench_msg(42.0, np.array([0.1, -0.2, 0.3]), 5))
    assert f == 42.0
    np.testing.assert_allclose(tau, [0.1, -0.2, 0.3])
    w = cv.rotor_speeds_from_msg(cv.rotor_msg([1.0, 2.0, 3.0, 4.0], 5))
    np.testing.assert_allclose(w, [1, 2, 3, 4])
    pts = np.array([[1.0, 2.0, -3.0], [4.0, 5.0, -6.0]])
    p, t, y = cv.waypoints_from_path(cv.path_msg(pts, yaws_ned=[0.1, 0.2]))
    np.testing.assert_allclose(p, pts)
    assert t is None
    np.testing.assert_allclose(y, [0.1, 0.2], atol=1e-12)


@pytest.mark.parametrize('mutate, field', [
    (lambda m: setattr(m.header, 'frame_id', 'odom'), 'frame_id'),
    (lambda m: setattr(m.pose.pose.position, 'x', math.nan), 'position'),
    (lambda m: setattr(m.pose.pose.orientation, 'w', 0.0) or
     setattr(m.pose.pose.orientation, 'x', 0.0) or setattr(m.pose.pose.orientation, 'y', 0.0)
     or setattr(m.pose.pose.orientation, 'z', 0.0), 'orientation'),
    (lambda m: setattr(m.twist.twist.angular, 'y', math.inf), 'angular'),
])
def test_bad_odom_rejected_naming_field(mutate, field):
    st = _random_state(np.random.default_rng(4))
    msg = cv.odom_from_state(st, 0)
    mutate(msg)
    with pytest.raises(cv.MessageError, match=field):
        cv.state_from_odom(msg)


def test_path_errors():
    empty = cv.path_msg(np.zeros((0, 3)))
    with pytest.raises(cv.MessageError, match='empty'):
        cv.waypoints_from_path(empty)
    wrong = cv.path_msg(np.ones((2, 3)), frame_id='world')
    with pytest.raises(cv.MessageError, match='frame_id'):
        cv.waypoints_from_path(wrong)


def test_frames_involutions():
    rng = np.random.default_rng(5)
    v = rng.normal(size=3)
    np.testing.assert_array_equal(frames.ned_from_enu(frames.enu_from_ned(v)), v)
    np.testing.assert_array_equal(frames.frd_from_flu(frames.flu_from_frd(v)), v)
    R = Rotation.random(random_state=6).as_matrix()
    R2 = frames.R_enu_flu_from_R_ned_frd(R)
    np.testing.assert_allclose(R2, frames.A_ENU_NED @ R @ frames.B_FLU_FRD, atol=1e-15)
    # a body vector mapped to the world agrees in both conventions
    np.testing.assert_allclose(R2 @ frames.flu_from_frd(v), frames.enu_from_ned(R @ v),
                               atol=1e-14)


# -- issue 13 item 4: one quaternion rule for waypoints, odometry and attitude targets ----
def _path_with_orientation(q_xyzw):
    msg = cv.path_msg(np.array([[1.0, 0.0, -1.0], [2.0, 0.0, -1.0]]))
    for ps in msg.poses:
        ps.pose.orientation.x, ps.pose.orientation.y, ps.pose.orientation.z, \
            ps.pose.orientation.w = q_xyzw
    return msg


def _odom_with_orientation(q_xyzw):
    msg = cv.odom_from_state(_random_state(np.random.default_rng(7)), 0)
    o = msg.pose.pose.orientation
    o.x, o.y, o.z, o.w = q_xyzw
    return msg


def _target_with_orientation(q_xyzw):
    tg = AttitudeTarget(R_d=np.eye(3), Omega_d=np.zeros(3), dOmega_d=np.zeros(3),
                        phi_c=np.array([0.0, 0.0, 40.0]), f=40.0)
    msg = cv.attitude_target_msg(tg, np.zeros(3), 4.34, 1)
    r = msg.points[0].transforms[0].rotation
    r.x, r.y, r.z, r.w = q_xyzw
    return msg


READERS = {
    'waypoints': lambda q: cv.waypoints_from_path(_path_with_orientation(q)),
    'odom': lambda q: cv.state_from_odom(_odom_with_orientation(q)),
    'attitude_target': lambda q: cv.target_from_attitude_msg(_target_with_orientation(q), 4.34),
}


@pytest.mark.parametrize('reader', READERS)
@pytest.mark.parametrize('q, match', [
    ((0.0, 0.0, 0.1, 0.1), r'not a unit quaternion: norm 0\.141421'),   # issue 13: 89° off
    ((0.0, 0.0, 0.0, 0.0), 'finite non-zero quaternion'),
    ((math.nan, 0.0, 0.0, 1.0), 'finite non-zero quaternion'),
    ((0.0, 0.0, 0.0, 1.02), 'not a unit quaternion'),
])
def test_every_input_rejects_the_same_quaternions(reader, q, match):
    with pytest.raises(cv.MessageError, match=match):
        READERS[reader](q)


@pytest.mark.parametrize('reader', READERS)
def test_every_input_normalises_the_same_nearly_unit_quaternions(reader):
    """(0, 0, 0.38, 0.92) — typed with two digits, norm 0.995 — is a 45.8° turn about z
    for every input."""
    q = (0.0, 0.0, 0.38, 0.92)
    angle_enu = 2.0 * math.atan2(0.38, 0.92)
    got = READERS[reader](q)
    if reader == 'waypoints':
        _, _, yaws = got
        np.testing.assert_allclose(yaws, frames.yaw_ned_from_yaw_enu(angle_enu), atol=1e-12)
        return
    R = got.R if reader == 'odom' else got.R_d
    expect = frames.R_ned_frd_from_R_enu_flu(Rotation.from_rotvec([0, 0, angle_enu]).as_matrix())
    np.testing.assert_allclose(R, expect, atol=1e-14)


# -- the world frame (parameter world_frame: map or odom) and its TF ---------------------
@pytest.mark.parametrize('world', frames.WORLD_FRAMES)
def test_every_world_frame_message_carries_the_world_frame_and_readers_check_it(world):
    """Odometry, reference, attitude target, planned path, markers and waypoints carry the
    world frame they are built with; a reader expecting it accepts them, a reader
    expecting the other world frame rejects each with the field and both names."""
    other = next(f for f in frames.WORLD_FRAMES if f != world)
    rng = np.random.default_rng(7)
    st = _random_state(rng)
    ref = FlatOutput(t=0.2, b=rng.normal(size=3), v=rng.normal(size=3), a=rng.normal(size=3),
                     j=rng.normal(size=3), s=rng.normal(size=3), yaw=0.3)
    tgt = AttitudeTarget(R_d=st.R, Omega_d=rng.normal(size=3), dOmega_d=rng.normal(size=3),
                         phi_c=rng.normal(size=3) + [0, 0, 40.0], f=0.0, t=0.2)
    odom = cv.odom_from_state(st, 200_000_000, world)
    ref_msg = cv.reference_msg(ref, 200_000_000, world)
    tgt_msg = cv.attitude_target_msg(tgt, ref.b, 4.34, 200_000_000, world)
    path = cv.path_msg(np.array([[1.0, 0, -1], [2.0, 0, -1]]), frame_id=world)
    markers = cv.waypoint_markers(np.array([[1.0, 0, -1]]), world)
    assert [m.header.frame_id for m in (odom, ref_msg, tgt_msg, path)] == [world] * 4
    assert {ps.header.frame_id for ps in path.poses} == {world}
    assert markers.markers[0].header.frame_id == world
    readers = [('odom', lambda f: cv.state_from_odom(odom, f)),
               ('reference', lambda f: cv.flat_from_reference(ref_msg, f)),
               ('attitude_target', lambda f: cv.target_from_attitude_msg(tgt_msg, 4.34, f)),
               ('waypoints', lambda f: cv.waypoints_from_path(path, f))]
    for name, read in readers:
        read(world)
        with pytest.raises(cv.MessageError,
                           match=rf"{name}\.header\.frame_id must be '{other}', got '{world}'"):
            read(other)
    np.testing.assert_array_equal(cv.state_from_odom(odom, world).b, st.b)


def test_a_waypoint_pose_in_another_frame_than_the_path_is_rejected():
    path = cv.path_msg(np.array([[1.0, 0, -1], [2.0, 0, -1]]), frame_id='odom')
    path.poses[1].header.frame_id = 'map'
    with pytest.raises(cv.MessageError, match=r"poses\[1\]\.header\.frame_id must be 'odom'"):
        cv.waypoints_from_path(path, 'odom')
    path.poses[1].header.frame_id = ''          # empty: the Path's frame
    cv.waypoints_from_path(path, 'odom')


@pytest.mark.parametrize('world', frames.WORLD_FRAMES)
def test_transform_from_odom_is_the_odometry_pose(world):
    """The /tf transform of an odometry: world frame → base_link, the odometry's stamp,
    translation = its position and rotation = its orientation, bit for bit (a copy); as
    a transform it maps base_link's origin and axes where the pose puts them (checked
    against scipy on the core state: b_enu = A b_ned, R_enu_flu = A R B, round-off
    ~1e-16 per element). The same from a CDR view (what the simulator passes)."""
    from quad_geometric_control.ros.wire import cdr
    rng = np.random.default_rng(3)
    for k in range(50):
        st = _random_state(rng)
        t_ns = 1_700_000_000_123_456_789 + k
        odom = cv.odom_from_state(st, t_ns, world)
        for src in (odom, cdr.odometry(cdr.odom(st, t_ns, world))):
            tf = cv.transform_from_odom(src)
            assert type(tf).__name__ == 'TransformStamped'
            assert (tf.header.frame_id, tf.child_frame_id) == (world, 'base_link')
            assert cv.stamp_ns(tf.header.stamp) == t_ns
            p, q = odom.pose.pose.position, odom.pose.pose.orientation
            tr, rot = tf.transform.translation, tf.transform.rotation
            assert (tr.x, tr.y, tr.z) == (p.x, p.y, p.z)
            assert (rot.x, rot.y, rot.z, rot.w) == (q.x, q.y, q.z, q.w)
            np.testing.assert_allclose([tr.x, tr.y, tr.z], frames.enu_from_ned(st.b),
                                       rtol=0, atol=1e-15)
            R_tf = Rotation.from_quat([rot.x, rot.y, rot.z, rot.w]).as_matrix()
            np.testing.assert_allclose(R_tf, frames.R_enu_flu_from_R_ned_frd(st.R),
                                       rtol=0, atol=1e-14)
    # a fleet vehicle's transform: its child frame carries the namespace, the rest is equal
    fleet = cv.transform_from_odom(odom, '/uav1')
    assert fleet.child_frame_id == 'uav1/base_link' and fleet.header.frame_id == world
    fleet.child_frame_id = 'base_link'
    assert fleet == cv.transform_from_odom(odom)
