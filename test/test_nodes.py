"""Node-level tests, in-process: each test owns a Context; for a given input message a
node publishes exactly what the core function gives on the converted inputs."""
from __future__ import annotations

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import WrenchStamped
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import MultiDOFJointTrajectory

from graph_util import CONFIG, fresh_domain_id, spin_until
from quad_geometric_control.core.closed_loop import build_stages
from quad_geometric_control.core.laws.attitude import FiniteTimeAttitudeController
from quad_geometric_control.core.laws.mixer import Mixer
from quad_geometric_control.core.laws.position import PositionController, thrust_magnitude
from quad_geometric_control.core.params import load_scenario
from quad_geometric_control.core.so3 import exp_so3
from quad_geometric_control.core.types import RigidBodyState, with_heading
from quad_geometric_control.ros.wire import conversions as cv
from quad_geometric_control.ros.wire import qos

SCEN = CONFIG / 'paper_helix.yaml'


@pytest.fixture
def ctx():
    c = Context()
    rclpy.init(context=c, domain_id=fresh_domain_id())
    yield c
    rclpy.shutdown(context=c)


def _overrides(sc, group):
    """The scenario's parameters as parameter_overrides (what --params-file gives)."""
    out = []
    for g in ('shared', group):
        for k, v in sc.flat.get(g, {}).items():
            if isinstance(v, list) and not v:
                continue  # an empty list has no type on the wire; the node keeps [] anyway
            out.append(Parameter(k, value=v))
    return out


def _state(t=0.3):
    return RigidBodyState(R=exp_so3([0.2, -0.1, 0.3]), b=np.array([0.9, 0.1, -0.2]),
                          v=np.array([0.3, -0.2, 0.1]), Omega=np.array([0.1, 0.2, -0.3]), t=t)


class Harness:
    def __init__(self, ctx, node, out_topic, out_type):
        self.node = node
        self.ex = SingleThreadedExecutor(context=ctx)
        self.ex.add_node(node)
        self.io = rclpy.create_node('io', context=ctx)
        self.ex.add_node(self.io)
        self.got = []
        self.out_topic = out_topic
        self.io.create_subscription(out_type, out_topic, self.got.append, qos.STATE)

    def pub(self, topic, mtype):
        return self.io.create_publisher(mtype, topic, qos.STATE)

    def wait_matched(self, pubs):
        """Spin until every writer of the test's messages has matched its reader: the io
        node's writers the node's readers, and the node's output writer the io node's
        reader. The topics are volatile: a sample written before its writer has matched a
        reader is not delivered to it, and the test would wait for an output that never
        comes."""
        outs = [p for p in self.node.publishers
                if p.topic_name.rsplit('/', 1)[-1] == self.out_topic]
        assert outs, f'the node has no publisher on {self.out_topic!r}'
        assert spin_until(self.ex, lambda: all(p.get_subscription_count() >= 1
                                               for p in (*pubs, *outs)), 10.0)

    def spin_for_output(self, n=1):
        assert spin_until(self.ex, lambda: len(self.got) >= n, 10.0)
        return self.got[-1]

    def close(self):
        self.ex.shutdown()
        self.node.destroy_node()
        self.io.destroy_node()


def test_position_control_node_equals_core(ctx):
    from quad_geometric_control.ros.position_control_node import PositionControlNode
    sc = load_scenario(SCEN)
    node = PositionControlNode(context=ctx, parameter_overrides=_overrides(sc, 'position_control'))
    h = Harness(ctx, node, 'attitude_target', MultiDOFJointTrajectory)
    try:
        p_odom, p_ref = h.pub('odom', Odometry), h.pub('reference', MultiDOFJointTrajectory)
        h.wait_matched([p_odom, p_ref])
        st = _state()
        t_ns = 300_000_000
        traj = build_stages(sc).trajectory
        ref = with_heading(traj.sample(0.3), 0.0)
        odom_msg = cv.odom_from_state(st, t_ns)
        ref_msg = cv.reference_msg(ref, t_ns)
        p_odom.publish(odom_msg)
        p_ref.publish(ref_msg)
        out = h.spin_for_output()
        core = PositionController(sc.vehicle.mass, sc.vehicle.g, sc.position, sc.sim.h)
        expect = core.update(cv.state_from_odom(odom_msg), cv.flat_from_reference(ref_msg))
        got = cv.target_from_attitude_msg(out, sc.vehicle.mass)
        np.testing.assert_allclose(got.R_d, expect.R_d, atol=1e-15)
        np.testing.assert_allclose(got.Omega_d, expect.Omega_d, atol=1e-15)
        np.testing.assert_allclose(got.dOmega_d, expect.dOmega_d, atol=1e-14)
        np.testing.assert_allclose(got.phi_c, expect.phi_c, atol=1e-13)
        assert cv.stamp_ns(out.header.stamp) == t_ns
        # a repeated stamp re-publishes the same answer (state not advanced twice)
        p_odom.publish(odom_msg)
        out2 = h.spin_for_output(2)
        assert out2.points[0].velocities[0].angular == out.points[0].velocities[0].angular
    finally:
        h.close()


def test_attitude_control_node_equals_core(ctx):
    from quad_geometric_control.ros.attitude_control_node import AttitudeControlNode
    sc = load_scenario(SCEN)
    node = AttitudeControlNode(context=ctx, parameter_overrides=_overrides(sc, 'attitude_control'))
    h = Harness(ctx, node, 'wrench_cmd', WrenchStamped)
    try:
        p_odom = h.pub('odom', Odometry)
        p_tg = h.pub('attitude_target', MultiDOFJointTrajectory)
        h.wait_matched([p_odom, p_tg])
        st = _state()
        t_ns = 300_000_000
        pc = PositionController(sc.vehicle.mass, sc.vehicle.g, sc.position, sc.sim.h)
        traj = build_stages(sc).trajectory
        target = pc.update(st, with_heading(traj.sample(0.3), 0.0))
        odom_msg = cv.odom_from_state(st, t_ns)
        tg_msg = cv.attitude_target_msg(target, np.zeros(3), sc.vehicle.mass, t_ns)
        p_odom.publish(odom_msg)
        p_tg.publish(tg_msg)
        out = h.spin_for_output()
        st_w = cv.state_from_odom(odom_msg)
        tg_w = cv.target_from_attitude_msg(tg_msg, sc.vehicle.mass)
        tau = FiniteTimeAttitudeController(sc.vehicle.J, sc.attitude).update(st_w, tg_w)
        f = thrust_magnitude(tg_w.phi_c, st_w.R, sc.position.f_min, sc.position.f_max)
        f_got, tau_got = cv.wrench_from_msg(out)
        assert f_got == f
        np.testing.assert_array_equal(tau_got, tau)
    finally:
        h.close()


def test_mixer_node_equals_core(ctx):
    from quad_geometric_control.ros.mixer_node import MixerNode
    sc = load_scenario(SCEN)
    node = MixerNode(context=ctx, parameter_overrides=_overrides(sc, 'mixer'))
    h = Harness(ctx, node, 'rotor_cmd', JointState)
    try:
        p = h.pub('wrench_cmd', WrenchStamped)
        h.wait_matched([p])
        for k, (f, tau) in enumerate([(42.0, [0.1, -0.2, 0.01]), (90.0, [5.0, 3.0, 2.0])]):
            msg = cv.wrench_msg(f, np.array(tau), 10_000_000 * k)
            p.publish(msg)
            out = h.spin_for_output(k + 1)
            f_w, tau_w = cv.wrench_from_msg(msg)
            res = Mixer(sc.vehicle.rotor).mix(f_w, tau_w)
            np.testing.assert_array_equal(cv.rotor_speeds_from_msg(out), res.omega)
            assert cv.stamp_ns(out.header.stamp) == 10_000_000 * k
    finally:
        h.close()


@pytest.mark.parametrize('case', ['ideal', 'rotors_motor_lag'])
def test_simulator_node_steps_the_core_plant(ctx, case):
    """The simulator node is core/plant's Plant behind topics: with ideal actuators it
    steps on wrench_cmd and applies (f, τ); with rotors on rotor_cmd through the rotor
    model (here with a 50 ms lag). Three lockstep steps equal Plant.step on the converted
    commands (to the conversions' round-off, ~1e-15 on states of size ~1)."""
    from quad_geometric_control.core.params import read_param_file, scenario_from_flat, \
        validated_groups
    from quad_geometric_control.core.plant.vehicle import Plant
    from quad_geometric_control.ros.simulator_node import SimulatorNode
    if case == 'ideal':
        sc = load_scenario(SCEN)
    else:
        raw = read_param_file(CONFIG / 'paper_helix_rotors.yaml')
        raw['shared']['vehicle.motor_time_constant'] = 0.05
        sc = scenario_from_flat(validated_groups(raw))
    node = SimulatorNode(context=ctx, parameter_overrides=_overrides(sc, 'simulator'))
    h = Harness(ctx, node, 'odom', Odometry)
    plant = Plant.from_scenario(sc)
    ideal = sc.vehicle.actuators == 'ideal'
    try:
        topic, mtype = ('wrench_cmd', WrenchStamped) if ideal else ('rotor_cmd', JointState)
        p = h.pub(topic, mtype)
        h.wait_matched([p])
        h.spin_for_output()                                  # odom t_0 (re-published)
        for k in range(3):
            t_ns = 10_000_000 * k
            if ideal:
                msg = cv.wrench_msg(48.0 + k, np.array([0.3, -0.2, 0.05 * k]), t_ns)
                f, tau = cv.wrench_from_msg(msg)
                plant.step(f, tau)
            else:
                msg = cv.rotor_msg(np.array([700.0, 650.0 + 10 * k, 720.0, 600.0]), t_ns)
                plant.step(None, None, cv.rotor_speeds_from_msg(msg) ** 2)
            p.publish(msg)
            want = 10_000_000 * (k + 1)
            assert spin_until(h.ex, lambda: any(cv.stamp_ns(m.header.stamp) == want
                                                for m in h.got), 10.0)
        got = cv.state_from_odom(next(m for m in h.got
                                      if cv.stamp_ns(m.header.stamp) == 30_000_000))
        np.testing.assert_allclose(got.b, plant.state.b, atol=1e-12)
        np.testing.assert_allclose(got.v, plant.state.v, atol=1e-12)
        np.testing.assert_allclose(got.R, plant.state.R, atol=1e-12)
        np.testing.assert_allclose(got.Omega, plant.state.Omega, atol=1e-12)
        assert np.linalg.norm(plant.state.v - sc.sim.v0) > 1e-3   # the commands moved it
        assert node.plant.k == 3 and node.plant.rotor_speed == plant.rotor_speed
    finally:
        h.close()


def test_guidance_node_equals_core_and_rejects_bad_path(ctx):
    from quad_geometric_control.ros.guidance_node import GuidanceNode
    sc = load_scenario(SCEN)
    node = GuidanceNode(context=ctx, parameter_overrides=_overrides(sc, 'guidance'))
    h = Harness(ctx, node, 'reference', MultiDOFJointTrajectory)
    try:
        p = h.pub('odom', Odometry)
        h.wait_matched([p])
        p.publish(cv.odom_from_state(_state(), 1_230_000_000))
        out = cv.flat_from_reference(h.spin_for_output())
        expect = build_stages(sc).trajectory.sample(1.23)
        np.testing.assert_allclose(out.b, expect.b, atol=1e-15)
        np.testing.assert_allclose(out.j, expect.j, atol=1e-14)
        np.testing.assert_allclose(out.s, expect.s, atol=1e-13)
        # a Path in the wrong frame is rejected and the plan is unchanged
        before = node.guidance.trajectory
        node._on_waypoints(cv.path_msg(np.array([[1.0, 0, 0], [2.0, 0, 0]]), frame_id='odom'))
        assert node.guidance.trajectory is before
    finally:
        h.close()


def test_guidance_holds_waypoints_until_the_first_odometry_gives_the_time(ctx):
    """Guidance has no clock of its own (it does not read /clock): a Path before any
    odometry is planned from the first odometry's stamp, so the plan takes over one lead
    later (at least ``planning.lead_s``, in sim time as on the wall clock), not at 0 or at the
    node's system time. Planning runs on the replanner's worker: the plan is in force
    at the first odometry at or after its switch time."""
    from quad_geometric_control.ros.guidance_node import GuidanceNode
    sc = load_scenario(CONFIG / 'waypoint_flight.yaml')
    node = GuidanceNode(context=ctx, parameter_overrides=_overrides(sc, 'guidance'))
    h = Harness(ctx, node, 'reference', MultiDOFJointTrajectory)
    try:
        hover = node.guidance.trajectory
        node._on_waypoints(cv.path_msg(np.array([[0.0, 0, -1.0], [1.0, 0, -1.0]])))
        assert node.guidance.trajectory is hover          # held: no time to plan from
        p = h.pub('odom', Odometry)
        h.wait_matched([p])

        def odom(t):
            start = RigidBodyState(R=np.eye(3), b=np.array([0.0, 0.0, -1.0]),
                                   v=np.zeros(3), Omega=np.zeros(3), t=t)
            p.publish(cv.odom_from_state(start, int(round(t * 1e9))))
        odom(42.0)
        h.spin_for_output()
        assert node.guidance.trajectory is hover          # planning, not yet in force
        assert spin_until(h.ex, lambda: node.replanner._ready is not None, 20.0)
        # the lead is at least planning.lead_s, more when the planning-time model says so
        t_switch = node.replanner._ready[0].t_switch
        assert t_switch >= 42.0 + sc.guidance['planning.lead_s'] - 1e-12
        odom(t_switch + 0.01)
        h.spin_for_output(2)
        traj = node.guidance.trajectory
        assert traj is not hover and traj.t_start == pytest.approx(t_switch)
        np.testing.assert_allclose(traj.sample(traj.t_end).b, [1.0, 0.0, -1.0], atol=1e-9)
    finally:
        h.close()


def test_analytic_plan_starts_at_the_first_odometry(ctx):
    """trajectory.start: first_odometry — on a wall clock (a PX4 vehicle: epoch seconds)
    the helix starts at the first odometry's time, as it starts at t = 0 in simulation."""
    from quad_geometric_control.ros.guidance_node import GuidanceNode
    sc = load_scenario(SCEN)
    node = GuidanceNode(context=ctx, parameter_overrides=_overrides(sc, 'guidance') + [
        Parameter('trajectory.start', value='first_odometry')])
    h = Harness(ctx, node, 'reference', MultiDOFJointTrajectory)
    try:
        p = h.pub('odom', Odometry)
        h.wait_matched([p])
        t0 = 1_797_000_000_000_000_000                      # 2026, in ns
        helix = build_stages(sc).trajectory
        for k, dt in enumerate((0.0, 0.25)):
            p.publish(cv.odom_from_state(_state(), t0 + int(dt * 1e9)))
            out = cv.flat_from_reference(h.spin_for_output(k + 1))
            np.testing.assert_allclose(out.b, helix.sample(dt).b, atol=1e-6)
            np.testing.assert_allclose(out.v, helix.sample(dt).v, atol=1e-6)
    finally:
        h.close()


def test_parameter_validation_rejects_bad_values(ctx):
    from quad_geometric_control.ros.attitude_control_node import AttitudeControlNode
    sc = load_scenario(SCEN)
    node = AttitudeControlNode(context=ctx, parameter_overrides=_overrides(sc, 'attitude_control'))
    try:
        r = node.set_parameters([Parameter('kappa', value=float('nan'))])[0]
        assert not r.successful and 'kappa' in r.reason
        r = node.set_parameters([Parameter('K', value=[1.0, 1.1, 1.2])])[0]
        assert not r.successful and 'k1 > k2 > k3' in r.reason
        r = node.set_parameters([Parameter('vehicle.mass', value=5.0)])[0]
        assert not r.successful  # read-only physical constant
        r = node.set_parameters([Parameter('kappa', value=2.0)])[0]
        assert r.successful and node.stage.gains.kappa == 2.0
    finally:
        node.destroy_node()


def _tf2_msgs_importable() -> bool:
    import importlib.util
    return importlib.util.find_spec('tf2_msgs') is not None


@pytest.mark.parametrize('publish_tf', [True, False])
def test_simulator_publishes_odometry_in_the_world_frame_and_its_tf(ctx, capfd, publish_tf):
    """world_frame: odom — the simulator's odometry carries it. TF (world_frame →
    base_link, the odometry's stamp and pose) goes out on /tf where tf2_msgs is
    importable; where it is not, or publish_tf is false, the node logs exactly one info
    line saying TF is off and why, and runs on."""
    from quad_geometric_control.ros.simulator_node import SimulatorNode
    sc = load_scenario(SCEN)
    node = SimulatorNode(context=ctx, parameter_overrides=_overrides(sc, 'simulator') + [
        Parameter('world_frame', value='odom'), Parameter('publish_tf', value=publish_tf)])
    h = Harness(ctx, node, 'odom', Odometry)
    tfs = []
    if _tf2_msgs_importable():
        from tf2_msgs.msg import TFMessage
        h.io.create_subscription(TFMessage, '/tf', tfs.append, qos.TF)
    try:
        p = h.pub('wrench_cmd', WrenchStamped)
        h.wait_matched([p])
        first = h.spin_for_output()                          # odom t_0
        assert (first.header.frame_id, first.child_frame_id) == ('odom', 'base_link')
        p.publish(cv.wrench_msg(42.0, np.zeros(3), 0))       # one step: odom t_1 comes
        assert spin_until(h.ex, lambda: any(cv.stamp_ns(m.header.stamp) == 10_000_000
                                            for m in h.got), 10.0)
        assert {m.header.frame_id for m in h.got} == {'odom'}
        if publish_tf and _tf2_msgs_importable():
            assert spin_until(h.ex, lambda: len(tfs) >= 2, 10.0)
            by_stamp = {cv.stamp_ns(m.header.stamp): m for m in h.got}
            for msg in tfs:
                (tf,) = msg.transforms
                assert tf == cv.transform_from_odom(by_stamp[cv.stamp_ns(tf.header.stamp)])
                assert (tf.header.frame_id, tf.child_frame_id) == ('odom', 'base_link')
        else:
            err = capfd.readouterr().err
            why = ('tf2_msgs is not importable' if publish_tf else 'publish_tf is false')
            lines = [ln for ln in err.splitlines() if 'TF off' in ln]
            assert len(lines) == 1 and why in lines[0] and '[INFO]' in lines[0], err
            assert node.run.k == 1                          # it stepped all the same
    finally:
        h.close()


def test_stages_accept_their_world_frame_and_reject_the_other(ctx, capfd):
    """world_frame: odom — position control answers odometry and reference in odom with an
    attitude target in odom, and ignores (logs) odometry in map."""
    from quad_geometric_control.ros.position_control_node import PositionControlNode
    sc = load_scenario(SCEN)
    node = PositionControlNode(context=ctx, parameter_overrides=_overrides(
        sc, 'position_control') + [Parameter('world_frame', value='odom')])
    h = Harness(ctx, node, 'attitude_target', MultiDOFJointTrajectory)
    try:
        p_odom, p_ref = h.pub('odom', Odometry), h.pub('reference', MultiDOFJointTrajectory)
        h.wait_matched([p_odom, p_ref])
        ref = with_heading(build_stages(sc).trajectory.sample(0.3), 0.0)
        p_odom.publish(cv.odom_from_state(_state(), 300_000_000, 'map'))    # wrong frame
        p_ref.publish(cv.reference_msg(ref, 300_000_000, 'odom'))
        why = "odom ignored: odom.header.frame_id must be 'odom', got 'map'"
        err = ''

        def logged():
            nonlocal err
            err += capfd.readouterr().err
            return why in err
        assert spin_until(h.ex, logged, 10.0), err
        assert h.got == []                                   # nothing from map odometry
        p_odom.publish(cv.odom_from_state(_state(), 300_000_000, 'odom'))
        out = h.spin_for_output()
        assert out.header.frame_id == 'odom' and cv.stamp_ns(out.header.stamp) == 300_000_000
        cv.target_from_attitude_msg(out, sc.vehicle.mass, 'odom')
    finally:
        h.close()


def test_a_signal_while_the_node_is_being_made_is_a_clean_stop(tmp_path):
    """SIGINT after the node is in the graph but before its publishers exist (CI once hit
    it: rclpy's handler shut the context down, the next create_publisher raised "context
    is invalid" and the node died with a traceback, status 1): status 0, no traceback.
    An error while the context is still up is still raised."""
    import subprocess
    import sys
    script = '''
import sys
import rclpy
from rclpy.node import Node
from quad_geometric_control.ros.runtime import run_nodes
from quad_geometric_control.ros.wire import topics as T
def make(stop):
    node = Node('half_made')
    if stop:
        # what rclpy's signal handler does on SIGINT (from its own thread, so it can land
        # between two calls of a constructor): the context shut down
        rclpy.try_shutdown()
        return T.publisher(node, T.ROTOR_CMD) and node
    raise RuntimeError('a real error')
sys.exit(run_nodes([lambda: make(sys.argv[1] == 'stop')]))
'''
    env = dict(__import__('os').environ, ROS_DOMAIN_ID=str(fresh_domain_id()))
    stop = subprocess.run([sys.executable, '-c', script, 'stop'], capture_output=True,
                          text=True, env=env, timeout=120)
    assert stop.returncode == 0 and 'Traceback' not in stop.stderr, stop.stderr
    real = subprocess.run([sys.executable, '-c', script, 'error'], capture_output=True,
                          text=True, env=env, timeout=120)
    assert real.returncode == 1 and 'RuntimeError: a real error' in real.stderr, real.stderr
