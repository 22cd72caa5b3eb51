"""QoS against real publishers in another process: the stages' odometry and attitude
target inputs match a best-effort publisher (sensor-data QoS, as MAVROS and PX4's uXRCE
topics publish), and an inner topic's incompatible publisher is named in the log with the
policy.
"""
from __future__ import annotations

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import WrenchStamped
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import qos_profile_sensor_data
from trajectory_msgs.msg import MultiDOFJointTrajectory

from graph_util import CONFIG, Graph, fresh_domain_id, spin_until
from quad_geometric_control.core.closed_loop import build_stages, initial_state, with_heading
from quad_geometric_control.core.params import load_scenario
from quad_geometric_control.ros.wire import conversions as cv
from quad_geometric_control.ros.wire import qos

SCEN = CONFIG / 'paper_helix.yaml'


class Feed:
    """A test process's node: best-effort odometry, reliable reference, and what comes out."""

    def __init__(self, domain):
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node('feed', context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.odom = self.node.create_publisher(Odometry, 'odom', qos_profile_sensor_data)
        self.ref = self.node.create_publisher(MultiDOFJointTrajectory, 'reference', qos.STATE)
        self.wrench: dict[int, WrenchStamped] = {}
        self.node.create_subscription(
            WrenchStamped, 'wrench_cmd',
            lambda m: self.wrench.setdefault(cv.stamp_ns(m.header.stamp), m), qos.OBSERVER)

    def close(self):
        self.ex.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)


@pytest.fixture
def domain():
    return fresh_domain_id()


def test_best_effort_odometry_reaches_position_and_attitude_control(tmp_path, domain):
    sc = load_scenario(SCEN)
    traj = build_stages(sc).trajectory
    state = initial_state(sc)
    feed = Feed(domain)
    g = Graph(domain, SCEN, tmp_path)
    try:
        g.start('position_control', 'position_control_node')
        g.start('attitude_control', 'attitude_control_node')
        # both stages subscribe to odom; position control's attitude_target feeds attitude
        # control (and it subscribes best effort too)
        assert spin_until(feed.ex, lambda: feed.odom.get_subscription_count() >= 2
                          and feed.ref.get_subscription_count() >= 1, 60.0)
        sent = []
        for k in range(200):
            if len(feed.wrench) >= 20:
                break
            t_ns = k * 10_000_000
            ref = with_heading(traj.sample(t_ns * 1e-9), 0.0)
            feed.odom.publish(cv.odom_from_state(state, t_ns))
            feed.ref.publish(cv.reference_msg(ref, t_ns))
            sent.append(t_ns)
            spin_until(feed.ex, lambda t=t_ns: t in feed.wrench, 0.2)
        assert len(feed.wrench) >= 20, (len(feed.wrench), g.log('position_control'),
                                        g.log('attitude_control'))
        assert set(feed.wrench) <= set(sent)
        # a hover-like thrust for this state: f between the rotors' limits, near m g
        f = np.array([m.wrench.force.z for m in feed.wrench.values()])
        assert np.all((f > sc.position.f_min) & (f < sc.position.f_max))
        for name in ('position_control', 'attitude_control'):
            assert 'incompatible QoS' not in g.log(name), g.log(name)
    finally:
        g.close()
        feed.close()


def test_incompatible_publisher_on_an_inner_topic_is_named_with_the_policy(tmp_path, domain):
    """wrench_cmd stays reliable (lockstep's inner hops): a best-effort publisher there
    never matches the mixer, and the mixer's log says so, naming the topic and policy."""
    feed = Feed(domain)
    g = Graph(domain, SCEN, tmp_path)
    try:
        g.start('mixer', 'mixer_node')
        pub = feed.node.create_publisher(WrenchStamped, 'wrench_cmd', qos_profile_sensor_data)
        assert spin_until(feed.ex, lambda: "topic 'wrench_cmd'" in g.log('mixer')
                          and 'incompatible QoS' in g.log('mixer'), 60.0), g.log('mixer')
        assert 'RELIABILITY' in g.log('mixer')
        assert pub.get_subscription_count() == 0
    finally:
        g.close()
        feed.close()
