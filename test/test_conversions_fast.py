"""The scalar (float-by-float) conversions equal the plain composition of core/frames.py
and core/so3.py, to round-off, on random states (STYLE habit 7: fast path tested against
the slow one)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from quad_geometric_control.core import frames
from quad_geometric_control.core.so3 import matrix_from_quat_xyzw, quat_xyzw_from_matrix
from quad_geometric_control.core.types import AttitudeTarget, RigidBodyState
from quad_geometric_control.ros.wire import conversions as cv


def _rotations(rng, n):
    Rs = list(Rotation.random(n - 3, random_state=rng.integers(1 << 31)).as_matrix())
    # near the branch points of the quaternion extraction (trace ≈ -1: 180° turns)
    Rs += [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]),
           Rotation.from_rotvec([0.0, 0.0, np.pi - 1e-9]).as_matrix()]
    return Rs


def _xyzw(q):
    return np.array([q.x, q.y, q.z, q.w])


def test_odom_out_equals_frames_composition():
    rng = np.random.default_rng(11)
    for R in _rotations(rng, 100):
        st = RigidBodyState(R=R, b=rng.normal(size=3), v=rng.normal(size=3),
                            Omega=rng.normal(size=3), t=0.0)
        msg = cv.odom_from_state(st, 123)
        p = msg.pose.pose.position
        np.testing.assert_array_equal([p.x, p.y, p.z], frames.enu_from_ned(st.b))
        q_ref = quat_xyzw_from_matrix(frames.R_enu_flu_from_R_ned_frd(R))
        np.testing.assert_allclose(_xyzw(msg.pose.pose.orientation), q_ref, atol=1e-15)
        lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
        np.testing.assert_allclose([lin.x, lin.y, lin.z], frames.flu_from_frd(R.T @ st.v),
                                   rtol=0, atol=2e-15)
        np.testing.assert_array_equal([ang.x, ang.y, ang.z], frames.flu_from_frd(st.Omega))


def test_odom_in_equals_frames_composition():
    rng = np.random.default_rng(12)
    for R in _rotations(rng, 100):
        msg = cv.odom_from_state(RigidBodyState(R=R, b=rng.normal(size=3),
                                                v=rng.normal(size=3),
                                                Omega=rng.normal(size=3)), 5)
        q = msg.pose.pose.orientation
        q.x, q.y, q.z, q.w = (_xyzw(q) * (1.0 + 1e-4)).tolist()   # not quite unit: normalised
        st = cv.state_from_odom(msg)
        R_ref = frames.R_ned_frd_from_R_enu_flu(matrix_from_quat_xyzw(_xyzw(q)))
        np.testing.assert_array_equal(st.R, R_ref)
        p, lin, ang = msg.pose.pose.position, msg.twist.twist.linear, msg.twist.twist.angular
        np.testing.assert_array_equal(st.b, frames.ned_from_enu([p.x, p.y, p.z]))
        np.testing.assert_allclose(st.v, R_ref @ frames.frd_from_flu([lin.x, lin.y, lin.z]),
                                   rtol=0, atol=2e-15)
        np.testing.assert_array_equal(st.Omega, frames.frd_from_flu([ang.x, ang.y, ang.z]))
        assert isinstance(st.R, np.ndarray) and st.R.shape == (3, 3)


def test_attitude_target_equals_frames_composition():
    rng = np.random.default_rng(13)
    for R_d in _rotations(rng, 50):
        tg = AttitudeTarget(R_d=R_d, Omega_d=rng.normal(size=3), dOmega_d=rng.normal(size=3),
                            phi_c=rng.normal(size=3) * 10, f=40.0)
        b_d = rng.normal(size=3)
        msg = cv.attitude_target_msg(tg, b_d, 4.34, 7)
        tf = msg.points[0].transforms[0]
        np.testing.assert_allclose(_xyzw(tf.rotation),
                                   quat_xyzw_from_matrix(frames.R_enu_flu_from_R_ned_frd(R_d)),
                                   atol=1e-15)
        np.testing.assert_array_equal([tf.translation.x, tf.translation.y, tf.translation.z],
                                      frames.enu_from_ned(b_d))
        acc = msg.points[0].accelerations[0].linear
        np.testing.assert_array_equal([acc.x, acc.y, acc.z], frames.enu_from_ned(tg.phi_c / 4.34))
        back = cv.target_from_attitude_msg(msg, 4.34)
        np.testing.assert_array_equal(back.R_d, frames.R_ned_frd_from_R_enu_flu(
            matrix_from_quat_xyzw(_xyzw(tf.rotation))))
        np.testing.assert_array_equal(back.Omega_d, tg.Omega_d)
        np.testing.assert_array_equal(back.dOmega_d, tg.dOmega_d)


def test_rotor_speeds_any_order_and_rejections():
    msg = cv.rotor_msg(np.array([1.0, 2.0, 3.0, 4.0]), 0)
    msg.name = ['rotor_3', 'rotor_1', 'rotor_4', 'rotor_2']
    msg.velocity = [3.0, 1.0, 4.0, 2.0]
    np.testing.assert_array_equal(cv.rotor_speeds_from_msg(msg), [1.0, 2.0, 3.0, 4.0])
    msg.velocity = [3.0, -1.0, 4.0, 2.0]
    with pytest.raises(cv.MessageError, match='velocity'):
        cv.rotor_speeds_from_msg(msg)
    msg.velocity = [3.0, 1.0, 4.0]
    with pytest.raises(cv.MessageError, match='one velocity each'):
        cv.rotor_speeds_from_msg(msg)
    wm = cv.wrench_msg(10.0, np.array([0.1, 0.2, 0.3]), 0)
    wm.wrench.torque.y = float('nan')
    with pytest.raises(cv.MessageError, match='torque'):
        cv.wrench_from_msg(wm)
