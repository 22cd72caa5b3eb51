"""Property-based tests (hypothesis) of what users and links can throw at the code (issue 7).

* the core stages with random finite inputs: no NaN, rotations stay rotations, the mixer's
  saturation bounds hold;
* the waypoint validator (``Guidance.replan`` and ``conversions.waypoints_from_path``) with
  random Paths: a clean PlanRejected / MessageError or a valid plan, never another
  exception, never NaN in the plan;
* the MAVLink receiver with random, truncated and corrupted byte streams: never raises,
  counts what it drops.

Examples are bounded so that the file runs in well under 30 s.
"""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from quad_geometric_control.core.guidance import Guidance, PlanRejected
from quad_geometric_control.core.laws.attitude import AttitudeGains, FiniteTimeAttitudeController
from quad_geometric_control.core.laws.mixer import Mixer, RotorParams
from quad_geometric_control.core.laws.position import PositionController, PositionGains
from quad_geometric_control.core.plant.lgvi import LGVI
from quad_geometric_control.core.so3 import is_rotation, matrix_from_quat_wxyz
from quad_geometric_control.core.trajectory import HoverTrajectory
from quad_geometric_control.core.types import AttitudeTarget, FlatOutput, RigidBodyState

FUZZ = settings(max_examples=150, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])
J = np.diag([0.0820, 0.0845, 0.1377])
MASS, G = 4.34, 9.81
ROTOR = RotorParams()


def floats(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


def vec3(bound):
    return st.tuples(floats(-bound, bound), floats(-bound, bound),
                     floats(-bound, bound)).map(np.array)


@st.composite
def rotations(draw):
    q = np.array(draw(st.tuples(*[floats(-1.0, 1.0)] * 4)))
    if np.linalg.norm(q) < 1e-3:
        q = np.array([1.0, 0.0, 0.0, 0.0])
    return matrix_from_quat_wxyz(q / np.linalg.norm(q))


@st.composite
def states(draw, b=100.0, v=30.0, w=30.0):
    return RigidBodyState(R=draw(rotations()), b=draw(vec3(b)), v=draw(vec3(v)),
                          Omega=draw(vec3(w)), t=draw(floats(0.0, 100.0)))


@st.composite
def references(draw):
    yaw = draw(st.none() | floats(-10.0, 10.0))
    return FlatOutput(t=0.0, b=draw(vec3(100.0)), v=draw(vec3(20.0)), a=draw(vec3(30.0)),
                      j=draw(vec3(100.0)), s=draw(vec3(1000.0)), yaw=yaw,
                      yaw_rate=draw(floats(-5.0, 5.0)), yaw_acc=draw(floats(-20.0, 20.0)))


# -- core stages ------------------------------------------------------------------------
@FUZZ
@given(state=states(), ref=references(),
       s_d=st.sampled_from(['prop1', 'prop2', 'heading']),
       omega_d=st.sampled_from(['analytic', 'finite_difference']), steps=st.integers(1, 3))
def test_position_controller_finite_and_R_d_a_rotation(state, ref, s_d, omega_d, steps):
    gains = PositionGains(P=np.diag([38.0] * 3), L_v=np.diag([25.0] * 3), f_min=ROTOR.thrust_min,
                          f_max=ROTOR.thrust_max, s_d_method=s_d, omega_d_method=omega_d)
    pc = PositionController(MASS, G, gains, 0.01)
    for k in range(steps):
        tgt = pc.update(RigidBodyState(R=state.R, b=state.b, v=state.v, Omega=state.Omega,
                                       t=state.t + 0.01 * k), ref)
        assert is_rotation(tgt.R_d, 1e-9)
        assert gains.f_min <= tgt.f <= gains.f_max
        assert np.linalg.norm(tgt.phi_c) <= gains.f_max * (1 + 1e-12)
        for x in (tgt.phi_c, tgt.Omega_d, tgt.dOmega_d):
            assert np.all(np.isfinite(x))


@FUZZ
@given(state=states(), R_d=rotations(), Omega_d=vec3(20.0), dOmega_d=vec3(200.0),
       p=st.sampled_from([0.75, 1.1, 4.0 / 3.0, 1.9]), eps=st.sampled_from([0.0, 0.01]),
       kappa=floats(0.01, 20.0))
def test_attitude_controller_torque_finite(state, R_d, Omega_d, dOmega_d, p, eps, kappa):
    gains = AttitudeGains(K=(1.2, 1.1, 1.0), L_Omega=np.diag([3.5] * 3), k_p=4.5, kappa=kappa,
                          p=p, eps=eps)
    ctl = FiniteTimeAttitudeController(J, gains)
    tgt = AttitudeTarget(R_d=R_d, Omega_d=Omega_d, dOmega_d=dOmega_d, phi_c=MASS * G *
                         np.array([0, 0, 1.0]), f=MASS * G, t=state.t)
    tau = ctl.update(state, tgt)
    assert np.all(np.isfinite(tau))


@FUZZ
@given(f=floats(-500.0, 500.0), tau=vec3(50.0),
       limits=st.tuples(floats(0.0, 600.0), floats(10.0, 1500.0)))
def test_mixer_saturation_bounds_hold(f, tau, limits):
    lo, span = limits
    rotor = RotorParams(omega_min=lo, omega_max=lo + span)
    mix = Mixer(rotor).mix(f, tau)
    assert np.all(mix.omega_sq >= rotor.omega_min ** 2 * (1 - 1e-12) - 1e-9)
    assert np.all(mix.omega_sq <= rotor.omega_max ** 2 * (1 + 1e-12))
    assert np.all(np.isfinite(mix.omega)) and math.isfinite(mix.f)
    assert rotor.thrust_min * (1 - 1e-9) <= mix.f <= rotor.thrust_max * (1 + 1e-9)
    if not mix.saturated:   # a feasible command is produced exactly
        np.testing.assert_allclose([mix.f, *mix.tau], [f, *tau], atol=1e-9 * (1 + abs(f)))


@FUZZ
@given(f=floats(-1e3, 1e3), tau=vec3(1e3))
def test_mixer_rejects_nothing_finite_and_nan_cleanly(f, tau):
    Mixer(ROTOR).mix(f, tau)
    with pytest.raises(ValueError, match='finite'):
        Mixer(ROTOR).mix(float('nan'), tau)


@FUZZ
@given(state=states(w=30.0), f=floats(0.0, 200.0), tau=vec3(5.0),
       method=st.sampled_from(['implicit', 'explicit']), steps=st.integers(1, 20))
def test_lgvi_keeps_R_a_rotation_and_finite(state, f, tau, method, steps):
    plant = LGVI(MASS, J, 0.01, g=G, method=method)
    s = state
    for _ in range(steps):
        s = plant.step(s, f, tau)
    assert is_rotation(s.R, 1e-10)
    for x in (s.b, s.v, s.Omega):
        assert np.all(np.isfinite(x))


# -- waypoint validator -----------------------------------------------------------------
SPECIAL = st.sampled_from([float('nan'), float('inf'), -float('inf'), 0.0, 1e300, -1e-300])
coord = floats(-50.0, 50.0) | SPECIAL
HOVER = np.array([0.0, 0.0, -1.0])


def _check_plan(traj, t_now):
    ts = np.linspace(t_now, min(traj.t_end, t_now + 1e3), 25)
    for t in ts:
        r = traj.sample(t)
        for x in (r.b, r.v, r.a, r.j, r.s):
            assert np.all(np.isfinite(x))


@FUZZ
@given(pts=st.lists(st.tuples(coord, coord, coord), min_size=0, max_size=6),
       times=st.none() | st.lists(floats(-5.0, 30.0) | SPECIAL, min_size=0, max_size=7),
       yaws=st.none() | st.lists(floats(-20.0, 20.0) | SPECIAL, min_size=0, max_size=7),
       t_now=floats(0.0, 10.0), a_vehicle=st.none() | floats(0.0, 20.0))
def test_replan_rejects_cleanly_or_gives_a_finite_plan(pts, times, yaws, t_now, a_vehicle):
    g = Guidance(HoverTrajectory(HOVER), v_max=2.0, a_max=3.0, a_vehicle=a_vehicle)
    before = g.trajectory
    try:
        traj = g.replan(np.array(pts, dtype=float).reshape(-1, 3) if pts else np.zeros((0, 3)),
                        times, yaws, t_now)
    except PlanRejected:
        assert g.trajectory is before   # the current plan keeps flying
        return
    assert g.trajectory is traj
    _check_plan(traj, t_now)


@st.composite
def paths(draw):
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path
    msg = Path()
    msg.header.frame_id = draw(st.sampled_from(['map', 'map', 'map', 'odom', '']))
    for _ in range(draw(st.integers(0, 5))):
        ps = PoseStamped()
        ps.header.frame_id = draw(st.sampled_from(['', 'map', 'base_link']))
        ps.header.stamp.sec = draw(st.integers(0, 40))
        ps.header.stamp.nanosec = draw(st.integers(0, 999_999_999))
        p = ps.pose.position
        p.x, p.y, p.z = draw(coord), draw(coord), draw(coord)
        q = ps.pose.orientation
        q.x, q.y, q.z, q.w = (draw(floats(-1.0, 1.0) | SPECIAL) for _ in range(4))
        msg.poses.append(ps)
    zero_stamps = draw(st.booleans())
    if zero_stamps:
        for ps in msg.poses:
            ps.header.stamp.sec = ps.header.stamp.nanosec = 0
    return msg


@FUZZ
@given(msg=paths(), t_now=floats(0.0, 5.0))
def test_waypoints_from_path_then_replan_never_raises_anything_else(msg, t_now):
    from quad_geometric_control.ros.wire import conversions as cv
    g = Guidance(HoverTrajectory(HOVER), v_max=2.0, a_max=3.0, a_vehicle=9.0)
    try:
        pts, times, yaws = cv.waypoints_from_path(msg)
        assert np.all(np.isfinite(pts))
        traj = g.replan(pts, times, yaws, t_now)
    except (cv.MessageError, PlanRejected):
        return
    _check_plan(traj, t_now)


# -- MAVLink receiver -------------------------------------------------------------------
def _link():
    from quad_geometric_control.mavlink.connection import MavlinkLink
    from quad_geometric_control.sim.testing import memory_pipe
    return MavlinkLink(None, connection=memory_pipe()[0], timesync_period_s=0.0,
                       stream_rates_hz={}).open(now=0.0)


def _valid_stream(n: int) -> tuple[bytes, int]:
    """n HEARTBEATs from system 1 and the (fixed) length of one frame."""
    from pymavlink.dialects.v20 import common as m2
    mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = [m2.MAVLink_heartbeat_message(2, 12, 1 | (i % 2) * 128, 65536 * (i + 1), 3, 3)
              .pack(mav) for i in range(n)]
    assert len({len(f) for f in frames}) == 1
    return b''.join(frames), len(frames[0])


@FUZZ
@given(chunks=st.lists(st.binary(max_size=300), max_size=8))
def test_mavlink_random_bytes_never_raise(chunks):
    link = _link()
    for c in chunks:
        link.feed(c)
    link.poll(now=0.5)
    assert link.stats.rx_bytes == sum(map(len, chunks))


@FUZZ
@given(n=st.integers(1, 6), cut=st.integers(0, 60), flips=st.lists(
    st.tuples(st.integers(0, 10_000), st.integers(1, 255)), max_size=4),
    split=st.integers(1, 200))
def test_mavlink_truncated_and_corrupted_streams_are_counted(n, cut, flips, split):
    data, frame_len = _valid_stream(n)
    data = bytearray(data[:max(len(data) - cut, 0)])
    for pos, x in flips:
        if data:
            data[pos % len(data)] ^= x
    link = _link()
    for i in range(0, len(data), split):       # delivered in datagrams of `split` bytes
        link.feed(bytes(data[i:i + split]))
    s = link.stats
    assert s.rx_messages <= n
    if not flips and split % frame_len == 0:  # whole frames per datagram: all that is whole
        assert s.rx_messages == len(data) // frame_len
    if len(data) > s.rx_messages * frame_len:  # bytes that made no message were counted
        assert s.rx_bad + s.rx_unknown + s.rx_signature_rejected >= 1


def test_mavlink_valid_after_garbage_still_parses():
    link = _link()
    link.feed(b'\xfd\xff' + bytes(range(200)))    # a frame marker with a huge length
    before = link.stats.rx_messages
    link.feed(_valid_stream(2)[0])
    assert link.stats.rx_messages == before + 2
    assert link.stats.rx_bad >= 1
