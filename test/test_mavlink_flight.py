"""A waypoint flight over MAVLink: ``qgc-bringup --plant mavlink`` as separate processes.

guidance → position_control → mavlink_bridge → real UDP on loopback → the PX4-like test
vehicle (its own process, real time) → telemetry → bridge → ``odom``; the recorder
records. The test is a ROS node too: once the bridge reports ACTIVE (armed in OFFBOARD)
and the vehicle has climbed to the hover point, it publishes a square of waypoints on
``waypoints`` (all-zero stamps: guidance allocates the times) and follows the flight on
``odom`` and ``reference``. Both setpoint modes (attitude + thrust, body rates + thrust).
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from trajectory_msgs.msg import MultiDOFJointTrajectory

from graph_util import CONFIG, fresh_domain_id, graph_env
from quad_geometric_control.sim.testing import free_udp_port
from quad_geometric_control.ros.wire import conversions as cv
from quad_geometric_control.ros.wire import qos
from quad_geometric_control.tools.bag_analysis import read_bag

pytestmark = pytest.mark.slow   # real-time MAVLink flights through the graph

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
SCENARIO = CONFIG / 'waypoint_flight.yaml'
HOVER_NED = np.array([0.0, 0.0, -1.0])            # the scenario's hover plan
SQUARE_NED = np.array([[1.5, 0.0, -1.0], [1.5, 1.5, -1.0], [0.0, 1.5, -1.0],
                       [0.0, 0.0, -1.0]])
FLIGHT_S = 30.0                                     # bridge duration, ACTIVE time
# Tolerances. Measured here: max tracking error ‖b − b_d‖ over the square 8.0–8.6 cm in
# attitude mode (the test vehicle's attitude loop, like PX4's, lags R_d by 0.15 s; no
# attitude_lead_s in this scenario) and 0.6 cm in body_rates mode; final error at the
# last waypoint 0.2 mm. A wrong frame, sign or
# thrust map (the vehicle would not follow the square, or not hold altitude) fails by
# metres. The flight is real time on a shared 2-core machine, and what the machine's
# load does to it is of the order v·Δt for a delay Δt between telemetry and setpoint:
# a stall of the chain (the vehicle holds its last setpoint meanwhile) shows in the
# maximum (CI once: one 0.16 m spike in a flight whose error otherwise stayed under
# 3 mm), a median latency of 27 ms at a load of 8 in the RMS (5–6 cm, the square flown
# at up to 1.9 m/s). So the maximum is printed, and asserted are the RMS over the
# samples of the square below 0.15 m (~80 ms of delay throughout) and every corner
# reached within 0.15 m: both far inside the metres a wrong frame costs.
TRACK_RMS_TOL_M = 0.15
CORNER_TOL_M = 0.15
FINAL_TOL_M = 0.05


class Follower:
    """The test's node: odom and reference by stamp, and the waypoint publisher."""

    def __init__(self, domain: int):
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node('flight_probe', context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.odom: dict[int, np.ndarray] = {}
        self.ref: dict[int, np.ndarray] = {}
        self.node.create_subscription(Odometry, 'odom', self._on_odom, qos.OBSERVER)
        self.node.create_subscription(MultiDOFJointTrajectory, 'reference', self._on_ref,
                                      qos.OBSERVER)
        self.pub_wp = self.node.create_publisher(cv.Path, 'waypoints', qos.LATCHED)

    def _on_odom(self, msg):
        self.odom[cv.stamp_ns(msg.header.stamp)] = cv.state_from_odom(msg).b

    def _on_ref(self, msg):
        self.ref[cv.stamp_ns(msg.header.stamp)] = cv.flat_from_reference(msg).b

    def spin_until(self, pred, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if pred():
                return True
            self.ex.spin_once(timeout_sec=0.02)
        return pred()

    def close(self):
        self.ex.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)


def read(path) -> str:
    try:
        return path.read_text(errors='replace')
    except OSError:
        return ''


@pytest.mark.parametrize('mode, compose', [('attitude', False), ('body_rates', False),
                                           ('attitude', True)],
                         ids=['attitude', 'body_rates', 'attitude-composed'])
def test_waypoint_flight_through_bridge_to_the_test_vehicle(tmp_path, mode, compose):
    """Composed (``--compose``): guidance, position_control and the bridge in one process
    (ros/control_chain.py), one log; the flight, the recording and the analysis the same."""
    domain, port = fresh_domain_id(), free_udp_port()
    out = tmp_path / 'run'
    cmd = [sys.executable, '-m', 'quad_geometric_control.tools.bringup', str(SCENARIO),
           '--out', str(out), '--plant', 'mavlink', '--bridge-mode', mode,
           '--mavlink-port', str(port), '--duration', str(FLIGHT_S),
           '--domain-id', str(domain), '--timeout', '90'] + (['--compose'] if compose else [])
    follower = Follower(domain)
    bringup = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               env=graph_env(domain), start_new_session=True, text=True)
    logs = out / 'logs'
    bridge_log, guidance_log = ((logs / 'control_chain.log',) * 2 if compose
                                else (logs / 'mavlink_bridge.log', logs / 'guidance.log'))
    try:
        assert follower.spin_until(lambda: '-> active' in read(bridge_log), 40.0), \
            read(bridge_log)
        # climb to the hover point and settle (the vehicle takes off from the ground)
        def hovering():
            if not follower.odom:
                return False
            return np.linalg.norm(follower.odom[max(follower.odom)] - HOVER_NED) < 0.05
        assert follower.spin_until(hovering, 10.0), follower.odom[max(follower.odom)]
        follower.spin_until(lambda: False, 1.0)
        # the waypoints, in map/ENU on the wire, times left to guidance
        follower.pub_wp.publish(cv.path_msg(SQUARE_NED))
        t_pub = max(follower.odom)
        assert follower.spin_until(lambda: "4 waypoints" in read(guidance_log), 15.0), \
            read(guidance_log)
        m = re.search(r'new plan #[0-9]+: 4 waypoints, t = ([0-9.]+) \.\. ([0-9.]+) s',
                      read(guidance_log))
        assert m is not None, read(guidance_log)
        t_start, t_end = float(m.group(1)), float(m.group(2))
        assert follower.spin_until(lambda: max(follower.odom) * 1e-9 > t_end + 2.0,
                                   t_end - t_start + 30.0), 'the plan did not finish'
        rc = bringup.wait(timeout=60.0)
        output = bringup.stdout.read()
        assert rc == 0, output
    finally:
        if bringup.poll() is None:
            bringup.terminate()
            bringup.wait(timeout=30.0)
        follower.close()

    # tracking over the square: odom against the reference guidance computed from it
    common = sorted(k for k in follower.odom.keys() & follower.ref.keys() if k > t_pub)
    assert len(common) > 0.5 * 50 * (t_end - t_start)      # ≥ half the 50 Hz samples
    err = np.array([np.linalg.norm(follower.odom[k] - follower.ref[k]) for k in common])
    flown = np.array([follower.odom[k] for k in common])
    # the square was flown: every corner visited
    for corner in SQUARE_NED:
        assert np.min(np.linalg.norm(flown - corner, axis=1)) < CORNER_TOL_M, corner
    last = max(follower.odom)
    final = np.linalg.norm(follower.odom[last] - SQUARE_NED[-1])
    stats = json.loads((out / 'bridge_stats.json').read_text())
    print(f'\n[{mode}] square {t_end - t_start:.1f} s: max tracking error {err.max() * 100:.2f} cm, '
          f'RMS {np.sqrt(np.mean(err ** 2)) * 100:.2f} cm, final {final * 1000:.2f} mm; '
          f'bridge {stats}')
    assert np.sqrt(np.mean(err ** 2)) < TRACK_RMS_TOL_M
    assert final < FINAL_TOL_M
    # the bridge streamed steadily and measured its latency; PX4 needs > 2 Hz, we ask 50
    # PX4 needs > 2 Hz; the rate reached (nominal 50 Hz) depends on the load: not asserted
    assert stats['setpoint_rate_hz_recent'] > 2.0 and stats['latency_samples'] > 100
    assert stats['thrust_saturations'] == 0 and stats['targets_rejected'] == 0
    assert 'requested AUTO.LOITER' in read(bridge_log)
    assert 'vehicle confirmed AUTO.LOITER' in read(bridge_log)
    vlog = read(out / 'logs' / 'vehicle.log')
    assert 'OFFBOARD -> AUTO.LOITER' in vlog, vlog[-2000:]
    # the recording: wall-clock stamps, odom and the chain's topics all there
    bag = read_bag(out / 'bag')
    counts = bag.counts()
    assert counts.get('/odom', 0) > 50 * FLIGHT_S * 0.8, counts
    for t in ('/reference', '/attitude_target', '/waypoints', '/planned_path'):
        assert counts.get(t, 0) > 0, (t, counts)

    # qgc-analyze on the flight's bag (a MAVLink bag: no wrench_cmd / rotor_cmd) measures
    # the same tracking over the square as the probe: the same odom and reference
    # messages by stamp, so the two RMS differ only by the samples one of the two
    # readers missed (each is a keep-last-10 reader of 50 Hz topics) — a few per cent
    from quad_geometric_control.tools.bag_analysis import analyze_bag
    from quad_geometric_control.tools.plots import FIGURES
    an = tmp_path / 'analysis'
    metrics = analyze_bag(out / 'bag', an, scenario=SCENARIO, window=(t_start, t_end))
    inside = [k for k in common if t_start * 1e9 <= k <= t_end * 1e9]
    rms = float(np.sqrt(np.mean([np.sum((follower.odom[k] - follower.ref[k]) ** 2)
                                 for k in inside])))
    assert metrics['plant'] == 'mavlink'
    assert metrics['rms_position_error_m'] == pytest.approx(rms, rel=0.2, abs=1e-3)
    assert metrics['rms_position_error_m'] <= metrics['max_position_error_m'] < 1.0
    assert metrics['bag_rows'] > 0.5 * 50 * (t_end - t_start)
    assert metrics['bridge_mode'] == mode and metrics['chain_latency_median_ms'] > 0.0
    assert 0.0 <= metrics['tracking_lag_s'] < 0.5
    assert [f for f in FIGURES if (an / f).exists()] == list(FIGURES[:4])  # no rotor figure
    # without a window: the time the vehicle followed our setpoints (offboard_state)
    whole = analyze_bag(out / 'bag', tmp_path / 'whole', scenario=SCENARIO, plots=False)
    info = json.loads((tmp_path / 'whole' / 'bag_info.json').read_text())
    assert info['window'] == 'offboard_state active'
    assert whole['T_s'] == pytest.approx(FLIGHT_S, abs=3.0)
    # the bag describes itself: bring-up had the recorder write the scenario file into it,
    # and the analysis without --scenario uses that one (the same figures as above)
    own = analyze_bag(out / 'bag', tmp_path / 'own', window=(t_start, t_end), plots=False)
    assert json.loads((tmp_path / 'own' / 'bag_info.json').read_text())['scenario'] == \
        'recorded in the bag'
    assert (tmp_path / 'own' / 'scenario.yaml').read_text() == SCENARIO.read_text()
    assert own['rms_position_error_m'] == metrics['rms_position_error_m']
