"""Bring-up supervises separate node processes; namespaces isolate vehicles."""
from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor

from graph_util import CONFIG, REPO, Graph, fresh_domain_id, graph_env, seen_tail, spin_until
from quad_geometric_control.ros.wire import cdr
from quad_geometric_control.ros.wire import conversions as cv
from quad_geometric_control.ros.wire import qos

pytestmark = pytest.mark.slow   # whole bring-ups


def _bringup(tmp_path, domain, *extra):
    cmd = [sys.executable, '-m', 'quad_geometric_control.tools.bringup',
           str(CONFIG / 'paper_helix.yaml'), '--out', str(tmp_path / 'run'), '--no-record',
           '--domain-id', str(domain), *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=graph_env(domain), cwd=REPO)


def _kill_mid_run(bringup: subprocess.Popen, log, line: str, after_s: float, module: str,
                  timeout_s: float) -> str:
    """Once the log file ``log`` holds ``line`` (within 90 s) and ``after_s`` later, SIGKILL
    bring-up's node process whose command line names ``module``; bring-up's output."""
    try:
        deadline = time.monotonic() + 90.0
        while time.monotonic() < deadline and not (log.exists() and line in log.read_text()):
            time.sleep(0.2)
        time.sleep(after_s)
        r = subprocess.run(['pgrep', '-P', str(bringup.pid), '-f', module],
                           capture_output=True, text=True)
        pids = [int(x) for x in r.stdout.split()]
        assert pids, f'{module} process not found'
        os.kill(pids[0], signal.SIGKILL)
        return bringup.communicate(timeout=timeout_s)[0]
    finally:
        if bringup.poll() is None:
            bringup.kill()


def test_bringup_completes_a_run(tmp_path):
    p = _bringup(tmp_path, fresh_domain_id(), '--duration', '0.5', '--timeout', '120')
    out, _ = p.communicate(timeout=180)
    assert p.returncode == 0, out
    assert 'simulator finished the run' in out
    stats = json.loads((tmp_path / 'run' / 'sim_stats.json').read_text())
    assert stats['steps'] == 50 and stats['sim_time_s'] == 0.5


def test_bringup_reports_a_killed_node_and_stops(tmp_path):
    p = _bringup(tmp_path, fresh_domain_id(), '--duration', '1000', '--timeout', '120')
    out = _kill_mid_run(p, tmp_path / 'run' / 'logs' / 'simulator.log', 'ready', 1.0,
                        'mixer_node', 60.0)
    assert p.returncode == 1, out
    assert 'node mixer died with status -9' in out
    # everything else was stopped: no child left
    r = subprocess.run(['pgrep', '-P', str(p.pid)], capture_output=True, text=True)
    assert r.stdout.strip() == ''


def test_composed_bringup_records_every_chain_topic(tmp_path):
    """--compose: the four stages in one process still publish every topic on DDS — the
    recorder gets all five chain topics at every stamp, and the bag's metrics are the
    offline run's (the analysis joins them by stamp)."""
    from quad_geometric_control.core.closed_loop import metrics_from_log, run_closed_loop
    from quad_geometric_control.core.params import load_scenario
    domain = fresh_domain_id()
    cmd = [sys.executable, '-m', 'quad_geometric_control.tools.bringup',
           str(CONFIG / 'paper_helix.yaml'), '--out', str(tmp_path / 'run'), '--compose',
           '--duration', '1.0', '--domain-id', str(domain), '--timeout', '150']
    r = subprocess.run(cmd, capture_output=True, text=True, env=graph_env(domain), cwd=REPO,
                       timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    assert sorted(p.name for p in (tmp_path / 'run' / 'logs').iterdir()) == [
        'control_chain.log', 'recorder.log', 'simulator.log']
    m = json.loads((tmp_path / 'run' / 'metrics.json').read_text())
    assert m['bag_complete'] and m['bag_rows'] == 101 and m['steps'] == 100
    sc = load_scenario(CONFIG / 'paper_helix.yaml')
    from dataclasses import replace
    log, _ = run_closed_loop(replace(sc, sim=replace(sc.sim, T=1.0)))
    off = metrics_from_log(log, sc.sim.h, 100)
    # the graph equals the offline run to 1e-6 m (test_graph.py); the metrics follow
    assert abs(m['final_position_error_m'] - off['final_position_error_m']) < 1e-6


FLEET = {'/uav1': [1.0, 0.0, 0.0], '/uav2': [0.0, 1.0, 0.0]}   # namespace: b(0), NED


class _FleetProbe:
    """Odometry of each fleet namespace and of the root, and /clock in arrival order."""

    def __init__(self, domain):
        from rosgraph_msgs.msg import Clock
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node('probe', context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.odom = {ns: {} for ns in (*FLEET, '/')}
        self.clock: list[int] = []
        self.clock_publishers = 0
        for ns in self.odom:
            self.node.create_subscription(
                Odometry, 'odom' if ns == '/' else f'{ns}/odom',
                lambda m, ns=ns: self.odom[ns].__setitem__(cv.stamp_ns(m.header.stamp),
                                                          cv.state_from_odom(m).b),
                qos.OBSERVER)
        self.node.create_subscription(
            Clock, '/clock', lambda m: self.clock.append(cv.stamp_ns(m.clock)), qos.OBSERVER)

    def spin_until(self, pred, timeout_s):
        def check():
            # the most /clock publishers seen at any time of the run
            self.clock_publishers = max(self.clock_publishers,
                                        self.node.count_publishers('/clock'))
            return pred()
        return spin_until(self.ex, check, timeout_s)

    def close(self):
        self.ex.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)


def test_a_fleet_flies_two_vehicles_on_one_clock(tmp_path):
    """Issue 14: one simulator flies /uav1 and /uav2 (fleet.namespaces, each from its own
    start) in lockstep and is the one /clock publisher; each vehicle's chain (composed, in
    its namespace) flies it. One /clock stream — its stamps never go back, as two
    interleaved clocks would — and each vehicle's odometry equal to its own offline run
    (a message of the other vehicle would be 1 m off); nothing in the root namespace."""
    domain = fresh_domain_id()
    scen = CONFIG / 'paper_helix.yaml'
    probe = _FleetProbe(domain)
    graphs = []
    N = 100
    try:
        for ns in FLEET:
            g = Graph(domain, scen, tmp_path, namespace=ns)
            graphs.append(g)
            g.start_controllers(composed=True)
        sim = Graph(domain, scen, tmp_path)
        graphs.append(sim)
        # in each namespace: the chain's odom reader and the probe's
        sim.start('simulator', 'simulator_node', duration=N * 0.01, start_gate='odom:2',
                  start_settle_s=2.0, **{'fleet.namespaces': [ns.strip('/') for ns in FLEET],
                                         'fleet.initial_positions_ned':
                                         [x for b0 in FLEET.values() for x in b0]})
        last = N * 10_000_000
        assert probe.spin_until(lambda: all(last in probe.odom[ns] for ns in FLEET)
                                and last in probe.clock, 120.0), \
            ({k: len(v) for k, v in probe.odom.items()}, sim.log('simulator'))
        sim.procs['simulator'].wait(timeout=30)
        assert sim.procs['simulator'].returncode == 0, sim.log('simulator')
        log_text = sim.log('simulator')
    finally:
        for g in graphs:
            g.close()
        probe.close()
    assert 'fleet of 2: /uav1, /uav2' in log_text
    assert probe.odom['/'] == {}    # nothing in the root namespace
    # TF (uav1/base_link, uav2/base_link) where tf2_msgs exists; else one line for the fleet
    tf_off = [ln for ln in log_text.splitlines() if 'TF off' in ln]
    assert len(tf_off) == (importlib.util.find_spec('tf2_msgs') is None), tf_off
    # one clock: one publisher, stamps on the step grid that never decrease, up to t_N
    # (a keep-last-1 writer may overwrite a /clock a lagging reader had not taken yet)
    assert probe.clock_publishers == 1
    assert probe.clock and probe.clock[-1] == last
    assert all(b >= a for a, b in zip(probe.clock, probe.clock[1:])), probe.clock
    assert all(c % 10_000_000 == 0 for c in probe.clock)
    from dataclasses import replace

    from quad_geometric_control.core.closed_loop import run_closed_loop
    from quad_geometric_control.core.params import load_scenario
    base = load_scenario(scen)
    for ns, start in FLEET.items():
        sc = replace(base, sim=replace(base.sim, T=N * 0.01, b0=np.array(start)))
        log, _ = run_closed_loop(sc)
        stamps = sorted(probe.odom[ns])
        idx = seen_tail(stamps, 10_000_000, last_ns=last)
        b = np.array([probe.odom[ns][s_] for s_ in stamps])
        np.testing.assert_allclose(b, log['b'][idx], atol=1e-6, err_msg=ns)


def test_bringup_flies_a_fleet_and_records_each_vehicle(tmp_path):
    """qgc-bringup --vehicles 2: one simulator and /clock, per vehicle a composed chain and
    a recorder (DIR/uavK/bag, analysed into DIR/uavK/metrics.json). Vehicle 2 starts and
    flies its plan 2 m east: the same flight moved (the laws and the plant do not depend
    on where the plan is), so both end with the same tracking error."""
    domain = fresh_domain_id()
    out = tmp_path / 'run'
    cmd = [sys.executable, '-m', 'quad_geometric_control.tools.bringup',
           str(CONFIG / 'paper_helix.yaml'), '--out', str(out), '--vehicles', '2',
           '--spacing', '2.0', '--compose', '--duration', '1.0', '--domain-id', str(domain),
           '--timeout', '150']
    r = subprocess.run(cmd, capture_output=True, text=True, env=graph_env(domain), cwd=REPO,
                       timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    assert sorted(p.name for p in (out / 'logs').iterdir()) == [
        'simulator.log', 'uav1_control_chain.log', 'uav1_recorder.log',
        'uav2_control_chain.log', 'uav2_recorder.log']
    stats = json.loads((out / 'sim_stats.json').read_text())
    assert stats['vehicles'] == ['/uav1', '/uav2'] and stats['steps'] == 100
    m1, m2 = (json.loads((out / f'uav{k}' / 'metrics.json').read_text()) for k in (1, 2))
    assert m1['bag_complete'] and m2['bag_complete']
    # translation invariance: equal to round-off (the arithmetic differs by the offset)
    assert abs(m1['final_position_error_m'] - m2['final_position_error_m']) < 1e-9
    from quad_geometric_control.tools.bag_analysis import read_bag
    for k, east in ((1, 0.0), (2, 2.0)):
        bag = read_bag(out / f'uav{k}' / 'bag')
        odom = [cdr.odometry(m.raw) for m in bag.on(f'/uav{k}/odom')]
        assert odom and not bag.on(f'/uav{3 - k}/odom')       # its own vehicle only
        last = max(odom, key=lambda o: cv.stamp_ns(o.header.stamp))
        # ENU on the wire: east is x; the helix stays within 1 m of its axis
        assert abs(last.pose.pose.position.x - east) < 1.0, (k, last.pose.pose.position)


def test_a_second_clock_on_the_domain_is_refused(tmp_path):
    """Issue 14: a simulator started on a domain whose /clock another simulator already
    publishes (its run under way) refuses to start: one error naming the publishers, exit
    status 4; the running flight goes on to its end."""
    domain = fresh_domain_id()
    scen = CONFIG / 'waypoint_flight.yaml'   # a hover: free-running rides out a stall
    probe = _FleetProbe(domain)
    first, second = (Graph(domain, scen, tmp_path, namespace=ns) for ns in FLEET)
    try:
        first.start_controllers(composed=True)
        first.start('simulator', 'simulator_node', duration=20.0, mode='free_running',
                    start_gate='odom:1', start_settle_s=0.5)
        assert probe.spin_until(lambda: len(probe.odom['/uav1']) > 50, 120.0), \
            first.log('simulator')
        p = second.start('simulator', 'simulator_node', duration=20.0)
        rc = p.wait(timeout=120)
        text = second.log('simulator')
        assert rc == 4, text
        assert 'refusing to start a second clock' in text and '/uav1/simulator' in text, text
        assert probe.odom['/uav2'] == {} or max(probe.odom['/uav2']) == 0   # never stepped
        assert first.procs['simulator'].poll() is None, 'the running flight stopped'
        first.procs['simulator'].wait(timeout=60)
        assert first.procs['simulator'].returncode == 0, first.log('simulator')
    finally:
        first.close()
        second.close()
        probe.close()


def test_respawned_node_resumes_without_a_jump(tmp_path):
    """Kill position_control mid-flight under --respawn: bring-up restarts it, the
    lockstep simulator holds during the gap, and the restarted stage (analytic Ω_d, no
    history) resumes exactly: the flight still equals the offline run to 1e-6 m."""
    from dataclasses import replace

    from quad_geometric_control.core.closed_loop import run_closed_loop
    from quad_geometric_control.core.params import load_scenario
    domain = fresh_domain_id()
    import yaml
    # the rotor-limited helix: with ideal actuators the unregularised law (ε = 0) amplifies
    # the messages' round-off near convergence (NOTES 13) past 1e-6 m within 3 s
    doc = yaml.safe_load((CONFIG / 'paper_helix_rotors.yaml').read_text())
    doc['/**/position_control']['ros__parameters']['omega_d']['method'] = 'analytic'
    scen = tmp_path / 'helix_analytic.yaml'  # the helix, Ω_d without history
    scen.write_text(yaml.safe_dump(doc))
    sc = load_scenario(scen)
    duration = 3.0
    sc = replace(sc, sim=replace(sc.sim, T=duration))
    log, _ = run_closed_loop(sc)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = rclpy.create_node('probe', context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    odom = {}
    node.create_subscription(Odometry, 'odom', lambda m: odom.__setitem__(
        cv.stamp_ns(m.header.stamp), cv.state_from_odom(m).b), qos.OBSERVER)
    cmd = [sys.executable, '-m', 'quad_geometric_control.tools.bringup', str(scen), '--out',
           str(tmp_path / 'run'), '--no-record', '--respawn', '--duration', str(duration),
           '--domain-id', str(domain), '--timeout', '150', '--extra-odom-subscribers', '1']
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         env=graph_env(domain), cwd=REPO)
    try:
        assert spin_until(ex, lambda: len(odom) > 50, 90.0)
        r = subprocess.run(['pgrep', '-P', str(p.pid), '-f', 'position_control_node'],
                           capture_output=True, text=True)
        os.kill(int(r.stdout.split()[0]), signal.SIGKILL)
        n_kill = max(odom)
        assert spin_until(ex, lambda: int(duration * 1e9) in odom, 120.0)
        out, _ = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
        ex.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    assert p.returncode == 0, out
    assert 'respawned position_control' in out
    stamps = sorted(odom)
    assert stamps[-1] == int(duration * 1e9) and n_kill < stamps[-1]
    idx = [s // 10_000_000 for s in stamps]
    b = np.array([odom[s] for s in stamps])
    err = np.max(np.linalg.norm(b - log['b'][idx], axis=1))
    assert err < 1e-6, f'respawn changed the flight by {err:.3e} m'
    assert np.ptp(b[:, 0]) > 0.5  # the vehicle was flying the helix, not sitting still


def _diverging_scenario(tmp_path, **simulator):
    """The paper's helix with a roll torque of 50 N·m on the plant: ~6× what the rotors
    can answer (the mixer's roll authority is ~7.8 N·m), so the vehicle spins up at
    ~550 rad/s² and no controller can stop it."""
    from quad_geometric_control.core.param_yaml import dump_ros_params, read_ros_param_file
    doc = read_ros_param_file(CONFIG / 'paper_helix.yaml')
    doc['/**/simulator'].update({'disturbance.torque_frd': [50.0, 0.0, 0.0], **simulator})
    path = tmp_path / 'diverging.yaml'
    path.write_text(dump_ros_params(doc))
    return path


@pytest.mark.parametrize('simulator, reason', [
    ({}, 'beyond divergence.max_rate = 50'),
    # the envelope opened wide, and a start the implicit LGVI cannot step from (the paper
    # helix flies the explicit one): 112 rad/s about an axis off the principal ones,
    # h |Omega| = 1.1 rad per step, where its Newton solve does not converge
    ({'divergence.max_rate': 1e6, 'initial.omega_frd': [100.0, 50.0, 0.0],
      'integrator': 'implicit'},
     'the LGVI step failed: LGVI Newton solve for F did not converge'),
])
def test_a_diverging_vehicle_ends_the_run_cleanly_and_the_bag_keeps_it(tmp_path, simulator,
                                                                      reason):
    """Issue 13: the simulator reports the diverging vehicle and stops (exit status 3, the
    reason in its log and statistics) instead of dying inside the Newton solve; bring-up
    returns that status and the recorder closes a bag that holds the run up to there."""
    from quad_geometric_control.tools.bag_analysis import read_bag
    domain = fresh_domain_id()
    cmd = [sys.executable, '-m', 'quad_geometric_control.tools.bringup',
           str(_diverging_scenario(tmp_path, **simulator)), '--out', str(tmp_path / 'run'),
           '--duration', '5.0', '--domain-id', str(domain), '--timeout', '150']
    r = subprocess.run(cmd, capture_output=True, text=True, env=graph_env(domain), cwd=REPO,
                       timeout=240)
    out = r.stdout + r.stderr
    assert r.returncode == 3, out
    log = (tmp_path / 'run' / 'logs' / 'simulator.log').read_text()
    assert 'vehicle diverged stepping from t = ' in log and reason in log, log
    assert 'Traceback' not in log, log
    stats = json.loads((tmp_path / 'run' / 'sim_stats.json').read_text())
    assert reason in stats['diverged']
    # it ended long before the 5 s run: ~0.1 s of a 550 rad/s² spin-up reach 50 rad/s
    assert stats['steps'] < 200, stats
    bag = read_bag(tmp_path / 'run' / 'bag')
    assert bag.complete                   # closed by the recorder (metadata.yaml written)
    stamps = {cv.stamp_ns(cdr.odometry(m.raw).header.stamp) for m in bag.on('/odom')}
    # every step up to the divergence is in the bag, the last one the last good state
    assert stamps == {k * 10_000_000 for k in range(stats['steps'] + 1)}, \
        (len(stamps), stats['steps'])


def test_a_killed_recorder_continues_in_a_new_segment_and_the_run_says_so(tmp_path):
    """Issue 13 item 7: under --respawn a SIGKILLed recorder is started again into a new
    bag segment (not into the existing bag, which it would refuse), the run completes, and
    bring-up's summary and exit status (5) say the recording is incomplete. (30 s of wall
    time: the respawned recorder must be up before the free-running run ends, and starting
    a Python ROS process took > 10 s at a load of 10 on the 2 cores.)"""
    from quad_geometric_control.tools.bag_analysis import read_bag
    domain = fresh_domain_id()
    run = tmp_path / 'run'
    # a hover: free-running, the simulator holds the last command while the chain stalls
    # (starting the respawned recorder's Python stalled it for 1.2 s in CI), which a
    # hovering vehicle rides out; a helix flown on a held command diverged (exit 3)
    cmd = [sys.executable, '-m', 'quad_geometric_control.tools.bringup',
           str(CONFIG / 'waypoint_flight.yaml'), '--out', str(run), '--respawn', '--mode',
           'free_running', '--duration', '30.0', '--domain-id', str(domain), '--timeout', '150']
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         env=graph_env(domain), cwd=REPO)
    # once the run is under way and recorded for a while: the simulator's start gate opens,
    # 1 s of settle, then the steps (the bag is flushed every 0.2 s). (Counted from the
    # recorder's last match, a kill on a loaded machine once came before the first flush.)
    out = _kill_mid_run(p, run / 'logs' / 'simulator.log', 'start gate open', 2.5,
                        'recorder_node', 150.0)
    assert p.returncode == 5, out
    assert 'node recorder died with status -9' in out and 'respawned recorder' in out, out
    # over UDP: Fast DDS's shared memory does not recover the killed process's port (CI: a
    # respawned recorder on it matched every publisher and received nothing)
    assert 'DDS transport UDPv4' in out, out
    assert 'simulator finished the run' in out
    assert '[qgc-bringup] recording incomplete: the recorder was restarted 1 time(s)' in out
    # the first segment holds what was flushed before the kill, the second the rest of the
    # run, closed at its end
    a, b = read_bag(run / 'bag'), read_bag(run / 'bag.1')
    assert not a.complete and b.complete, out
    stamps = [{cv.stamp_ns(cdr.odometry(m.raw).header.stamp) for m in seg.on('/odom')}
              for seg in (a, b)]
    assert stamps[0] and stamps[1] and max(stamps[0]) < max(stamps[1])
    assert max(stamps[1]) == 3000 * 10_000_000         # the end of the run is recorded
