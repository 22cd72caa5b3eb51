"""Recorder tests: real node processes over DDS (one ROS domain per test), real bags.

* a lockstep flight in a namespace recorded at once to MCAP and to sqlite3 (plus a topic
  whose type is discovered at run time): N+1 distinct stamps on every chain topic, raw
  counts equal to what an independent subscriber received, the two bags hold the same
  bytes, every message deserialises with rclpy, the MCAP reads with mcap + mcap_ros2,
  metadata.yaml has what rosbag2 expects, timestamps are sim time;
* SIGINT (MCAP) / SIGTERM (sqlite3) mid-flight: complete bags whose last odom is within
  one control step of the simulator's time at the signal; SIGKILL: what was flushed is
  there (loss bound = flush_period_s of wall time) and ``recover_bag`` completes it;
* a path that exists, cannot be created, or a disk too full: exit 2 and a clear message.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
import yaml
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message

from graph_util import CONFIG, Graph, fresh_domain_id, graph_env
from quad_geometric_control.core.params import load_scenario
from quad_geometric_control.ros.wire import conversions as cv
from quad_geometric_control.ros.wire import topics as T
from quad_geometric_control.ros.wire.cdr import clock_ns_from_cdr
from quad_geometric_control.tools.bag_analysis import read_bag, recover_bag

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
# the rotor-limited helix: the simulator waits for the last stage (rotor_cmd) of the chain
SCENARIO = CONFIG / 'paper_helix_rotors.yaml'
H_NS = 10_000_000
CHAIN = tuple(t.name for t in T.CHAIN)
STAGE_TOPICS = ('reference', 'attitude_target', 'wrench_cmd', 'rotor_cmd')
SETTLE_S = 1.0  # the simulator's wait after its start gate opens (as qgc-bringup)


# -- helpers (test_bag_analysis uses them too) --------------------------------------------
FAST_DISCOVERY_XML = '''<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com">
  <participant profile_name="qgc_test_discovery" is_default_profile="true">
    <rtps><builtin><discovery_config>
      <initialAnnouncements><count>20</count><period><nanosec>100000000</nanosec></period>
      </initialAnnouncements>
      <leaseAnnouncement><nanosec>250000000</nanosec></leaseAnnouncement>
      <leaseDuration><sec>5</sec></leaseDuration>
    </discovery_config></builtin></rtps>
  </participant>
</profiles>
'''


@pytest.fixture
def fast_discovery(tmp_path, monkeypatch):
    """Fast DDS announces participants every 0.25 s instead of 3 s (for this test's
    processes only). With ~10 participants starting at once on 2 CPUs, a participant
    sometimes misses the others' first announcements and then finds them only at the
    next periodic one - seen here as a reader matching a publisher 3 s late."""
    xml = tmp_path / 'fastdds_discovery.xml'
    xml.write_text(FAST_DISCOVERY_XML)
    monkeypatch.setenv('FASTDDS_DEFAULT_PROFILES_FILE', str(xml))
    return xml


def start_recorder(tmp: Path, domain: int, name: str, namespace: str = '', **params):
    """The recorder as its own process; ``params`` as ``-p`` (no scenario block names it)."""
    cmd = [sys.executable, '-m', 'quad_geometric_control.ros.recorder_node', '--ros-args',
           '--params-file', str(SCENARIO), '-r', f'__node:={name}']
    for k, v in params.items():
        cmd += ['-p', f'{k}:={yaml.safe_dump(v, default_flow_style=True).strip()}'
                if not isinstance(v, str) else f'{k}:={v}']
    if namespace:
        cmd += ['-r', f'__ns:={namespace}']
    log = open(tmp / f'{name}.log', 'wb')
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                            env=graph_env(domain), start_new_session=True)


def log_of(tmp: Path, name: str) -> str:
    return (tmp / f'{name}.log').read_text(errors='replace')


def wait_for(pred, timeout_s: float, probe=None) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        if probe is not None:
            probe.spin(0.02)
        else:
            time.sleep(0.02)
    return pred()


def wait_until_quiet(probe, quiet_s: float = 1.0, timeout_s: float = 60.0) -> int:
    """Spin ``probe`` until no new /clock or /odom arrived for ``quiet_s`` (a paused
    simulator's last messages have all been delivered, however loaded the machine); the
    newest simulation time of the two. (Both: the simulator publishes a step's odom before
    its /clock, and a SIGSTOP between the two left /clock a step behind in CI.)"""
    newest = lambda: max(probe.sim_ns(), probe.odom_ns())   # noqa: E731
    last, t_last = newest(), time.monotonic()
    deadline = t_last + timeout_s
    while time.monotonic() < deadline and time.monotonic() - t_last < quiet_s:
        probe.spin(0.05)
        if newest() != last:
            last, t_last = newest(), time.monotonic()
    return last


def stop(p: subprocess.Popen, sig=signal.SIGINT, timeout_s: float = 15.0) -> int:
    if p.poll() is None:
        p.send_signal(sig)
    try:
        return p.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()
        raise AssertionError(f'process {p.args[2]} did not stop on {sig!r}') from None


class RawProbe:
    """A test-side subscriber in its own Context: raw copies of every chain topic and
    /clock, with the wall time of each /clock."""

    def __init__(self, domain: int, namespace: str = ''):
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node('probe', namespace=namespace or None, context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.raw: dict[str, list[bytes]] = {t: [] for t in CHAIN + ('/clock',)}
        self.clock_wall: list[tuple[float, int]] = []
        self.subs = {}
        for t in CHAIN + ('/clock',):
            sub_qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.VOLATILE)
            self.subs[t] = self.node.create_subscription(
                T.BY_NAME[t].msg_type, t, lambda raw, t=t: self._on(t, raw), sub_qos,
                raw=True)

    def _on(self, topic: str, raw: bytes) -> None:
        self.raw[topic].append(raw)
        if topic == '/clock':
            self.clock_wall.append((time.monotonic(), clock_ns_from_cdr(raw)))

    def spin(self, timeout_s: float = 0.02) -> None:
        self.ex.spin_once(timeout_sec=timeout_s)

    def sim_ns(self) -> int:
        return self.clock_wall[-1][1] if self.clock_wall else -1

    def odom_ns(self) -> int:
        """Stamp of the newest odometry received."""
        return odom_stamp(self.raw['odom'][-1]) if self.raw['odom'] else -1

    def sim_ns_at(self, wall: float) -> int:
        """Newest /clock the probe had at wall time ``wall``."""
        older = [c for w, c in self.clock_wall if w <= wall]
        return older[-1] if older else -1

    def close(self) -> None:
        self.ex.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)


def header_stamp(topic_type: str, raw: bytes) -> int:
    return cv.stamp_ns(deserialize_message(raw, T.message_class(topic_type)).header.stamp)


def odom_stamp(raw: bytes) -> int:
    return header_stamp('nav_msgs/msg/Odometry', raw)


def fly(tmp: Path, domain: int, recorders: dict, duration: float, namespace: str = '',
        probe: RawProbe | None = None, scenario: Path = SCENARIO):
    """A lockstep flight whose every reader has matched every publisher before t_1.

    A volatile reader that matches a publisher late misses what went before (for
    ``ros2 bag record`` as much as for us); on this loaded 2-core machine discovery took up
    to 3 s. So the simulator's start gate holds t_0 until it sees every stage, recorder
    and the probe subscribed to the chain topics, plus a settle time for the others to
    find each other; meanwhile it re-sends t_0 (the copies of t_0 reach each reader from
    its match on, so their number differs between readers; t_1 .. t_N are exact).
    ``recorders``: name → params; ``scenario``: the parameter file of the graph. Returns
    (graph, recorder processes); the caller stops them (in a finally)."""
    g = Graph(domain, scenario, tmp, namespace=namespace)
    procs = {n: start_recorder(tmp, domain, n, namespace, **p) for n, p in recorders.items()}
    g.procs.update({f'rec:{n}': p for n, p in procs.items()})  # close() stops them too
    g.start_controllers()
    # The gate below sees a reader in the graph, which is not the stage's writer having
    # matched it (CI once recorded no `reference` at all: guidance matched a recorder only
    # after the flight). Each recorder logs its matched publishers, each probe reader
    # counts them: wait for the four stage writers there before the simulator starts.
    def matched() -> bool:
        logs = {n: log_of(tmp, n) for n in procs}
        return (all(f'{namespace}/{t}: 1 publisher(s) matched' in log
                    for log in logs.values() for t in STAGE_TOPICS)
                and (probe is None or all(probe.subs[t].get_publisher_count() >= 1
                                          for t in STAGE_TOPICS)))
    assert wait_for(matched, 60.0, probe), {n: log_of(tmp, n) for n in procs}
    readers = len(procs) + (probe is not None)
    # the stages' own readers; the simulator reads wrench_cmd with ideal actuators
    ideal = load_scenario(scenario).vehicle.actuators == 'ideal'
    gate = {'odom': 3, 'reference': 1, 'attitude_target': 1, 'wrench_cmd': 1 + ideal,
            'rotor_cmd': 0 + (not ideal)}
    g.start('simulator', 'simulator_node', duration=duration, stats_file=str(
        tmp / 'sim_stats.json'), start_gate=','.join(f'{t}:{k + readers}' for t, k in
                                                     gate.items()),
        start_settle_s=SETTLE_S)
    return g, procs


# -- tests --------------------------------------------------------------------------------
@pytest.mark.slow   # recorded graph runs
def test_flight_recorded_to_mcap_and_sqlite3(tmp_path, fast_discovery):
    domain, ns, duration = fresh_domain_id(), '/uav1', 1.0
    N = int(round(duration / 0.01))
    bags = {'rec_mcap': tmp_path / 'bag_mcap', 'rec_sqlite': tmp_path / 'bag_sqlite'}
    extra = [t.name for t in T.GRAPH] + ['chatter']   # std_msgs/String: type found at run time
    probe = RawProbe(domain, ns)
    from std_msgs.msg import String
    chatter = probe.node.create_publisher(String, 'chatter', QoSProfile(
        depth=10, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL))
    for i in range(3):
        chatter.publish(String(data=f'hello {i}'))
    g = None
    try:
        g, procs = fly(tmp_path, domain, {
            'rec_mcap': dict(output_dir=str(bags['rec_mcap']), topics=extra),
            'rec_sqlite': dict(output_dir=str(bags['rec_sqlite']), storage='sqlite3',
                               topics=extra)}, duration, ns, probe)
        sim = g.procs['simulator']
        assert wait_for(lambda: sim.poll() is not None, 60.0, probe), g.log('simulator')
        assert sim.returncode == 0, g.log('simulator')
        # the recorders are not in the loop: let the last messages arrive
        wait_for(lambda: False, 1.0, probe)
        for n, p in procs.items():
            assert stop(p) == 0, log_of(tmp_path, n)
    finally:
        if g is not None:
            g.close()
        probe.close()

    contents = {}
    for n, bag in bags.items():
        log = log_of(tmp_path, n)
        assert 'bag closed' in log and f'{ns}/chatter: recording as std_msgs/msg/String' in log, log
        c = read_bag(bag)
        assert c.complete
        contents[n] = c
        counts = c.counts()
        # lockstep: every chain topic has the N+1 stamps t_0 .. t_N, nothing else
        for t in CHAIN:
            stamps = {header_stamp(c.topics[f'{ns}/{t}'].msgtype, m.raw)
                      for m in c.on(f'{ns}/{t}')}
            assert stamps == set(range(0, (N + 1) * H_NS, H_NS)), (t, len(stamps))
        clocks = {clock_ns_from_cdr(m.raw) for m in c.on('/clock')}
        assert clocks == set(range(0, (N + 1) * H_NS, H_NS))
        # raw counts equal what was published: every reader (the probe too) matched every
        # publisher before t_1 (fly()), so from t_1 on the probe's copies are exactly the
        # recorders'; copies of t_0 go out while the graph discovers itself (see fly()).
        for t in CHAIN + ('/clock',):
            topic = t if t.startswith('/') else f'{ns}/{t}'
            stamp = clock_ns_from_cdr if t == '/clock' else (
                lambda r, typ=c.topics[topic].msgtype: header_stamp(typ, r))
            # (compared per stamp, not per byte string: a step that waited longer than
            # retry_s is re-published, and rclpy leaves CDR padding bytes uninitialised,
            # so two copies of one message need not be byte-identical)
            rec = sorted({stamp(m.raw) for m in c.on(topic) if stamp(m.raw) > 0})
            seen = sorted({stamp(r) for r in probe.raw[t] if stamp(r) > 0})
            assert rec == seen == list(range(H_NS, (N + 1) * H_NS, H_NS)), (n, t)
            assert sum(stamp(m.raw) > 0 for m in c.on(topic)) >= N, (n, t)
        # and the simulator's own invariant: each odom goes out with a /clock of its stamp
        # (from t_1 on: the copies of t_0 a reader gets depend on when it matched each
        # writer, and the /clock reader can match a moment before the odom reader - CI
        # once recorded 16 /clock t_0 and 15 odom t_0)
        odom_k = sorted(k for k in (odom_stamp(m.raw) for m in c.on(f'{ns}/odom')) if k)
        assert odom_k == sorted(k for k in (clock_ns_from_cdr(m.raw) for m in c.on('/clock'))
                                if k)
        assert counts[f'{ns}/planned_path'] == 1 and counts[f'{ns}/waypoint_markers'] == 1
        assert counts[f'{ns}/waypoints'] == 0          # registered, nobody published
        assert counts[f'{ns}/offboard_state'] == 0     # the bridge's: not in this graph
        assert [deserialize_message(m.raw, String).data for m in c.on(f'{ns}/chatter')] == \
            ['hello 0', 'hello 1', 'hello 2']   # latched: published before it was found
        # every message deserialises with rclpy into its recorded type
        for m in c.messages:
            deserialize_message(m.raw, T.message_class(c.topics[m.topic].msgtype))
        # timestamps are receive times in sim time (not wall time): readings of the
        # recorder's clock, which under use_sim_time only takes the values /clock gave it
        # (k h, none past the run). How far behind the stamp they lag is a timing figure
        # and depends on the load, so it is not asserted here.
        t_rx = np.array([m.t_ns for m in c.on(f'{ns}/odom')])
        assert t_rx.max() <= (N + 2) * H_NS
        assert np.all(t_rx % H_NS == 0) and t_rx.min() >= 0
        # metadata.yaml: what rosbag2 (Jazzy/Kilted, version 9) reads
        meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
        assert meta['version'] == 9
        assert meta['storage_identifier'] == ('mcap' if n == 'rec_mcap' else 'sqlite3')
        assert meta['relative_file_paths'] == [bag.name + ('.mcap' if n == 'rec_mcap'
                                                           else '.db3')]
        assert meta['message_count'] == len(c.messages)
        by_name = {x['topic_metadata']['name']: x for x in meta['topics_with_message_count']}
        assert set(by_name) == set(counts)
        for name, x in by_name.items():
            tm = x['topic_metadata']
            assert x['message_count'] == counts[name]
            assert tm['serialization_format'] == 'cdr'
            assert tm['type'] == c.topics[name].msgtype
            assert tm['type_description_hash'].startswith('RIHS01_')
            (q,) = tm['offered_qos_profiles']
            latched = name.rsplit('/', 1)[-1] in ('waypoints', 'planned_path',
                                                  'waypoint_markers', 'chatter',
                                                  'offboard_state')
            assert q['reliability'] == 'reliable'
            assert q['durability'] == ('transient_local' if latched else 'volatile'), name
            assert {'history', 'depth', 'deadline', 'lifespan', 'liveliness',
                    'liveliness_lease_duration', 'avoid_ros_namespace_conventions'} <= set(q)
        assert by_name[f'{ns}/odom']['topic_metadata']['type'] == 'nav_msgs/msg/Odometry'
    # both storages received the same bytes, but for the copies of t_0 (above)

    def comparable(c):
        def at_t0(m):
            if m.topic == '/clock':
                return clock_ns_from_cdr(m.raw) == 0
            if m.topic.rsplit('/', 1)[-1] in CHAIN:
                return header_stamp(c.topics[m.topic].msgtype, m.raw) == 0
            return False
        return sorted((m.topic, m.raw) for m in c.messages if not at_t0(m))
    a, b = (comparable(contents[n]) for n in bags)
    assert a == b
    # the MCAP file reads with the independent mcap + mcap_ros2 reader, same contents
    from mcap_ros2.reader import read_ros2_messages
    mc = list(read_ros2_messages(str(bags['rec_mcap'] / 'bag_mcap.mcap')))
    assert len(mc) == len(contents['rec_mcap'].messages)
    odom_mcap = {cv.stamp_ns(m.ros_msg.header.stamp): m.ros_msg.pose.pose.position
                 for m in mc if m.channel.topic == f'{ns}/odom'}
    for m in contents['rec_mcap'].on(f'{ns}/odom'):
        msg = deserialize_message(m.raw, T.message_class('nav_msgs/msg/Odometry'))
        p = odom_mcap[cv.stamp_ns(msg.header.stamp)]
        assert (p.x, p.y, p.z) == (msg.pose.pose.position.x, msg.pose.pose.position.y,
                                   msg.pose.pose.position.z)
    assert {m.channel.topic for m in mc} == {t for t, k in contents['rec_mcap'].counts().items()
                                             if k}


@pytest.mark.slow   # recorded graph runs
def test_signals_mid_flight_leave_readable_bags(tmp_path, fast_discovery):
    domain = fresh_domain_id()
    h_flush = 0.1
    bags = {n: tmp_path / n for n in ('int_mcap', 'term_sqlite', 'kill_mcap', 'kill_sqlite')}
    params = {
        'int_mcap': dict(output_dir=str(bags['int_mcap'])),
        'term_sqlite': dict(output_dir=str(bags['term_sqlite']), storage='sqlite3'),
        'kill_mcap': dict(output_dir=str(bags['kill_mcap']), flush_period_s=h_flush),
        'kill_sqlite': dict(output_dir=str(bags['kill_sqlite']), storage='sqlite3',
                            flush_period_s=h_flush),
    }
    probe = RawProbe(domain)
    g = None
    try:
        g, procs = fly(tmp_path, domain, params, 1000.0, probe=probe)
        assert wait_for(lambda: probe.sim_ns() >= 50 * H_NS, 60.0, probe), g.log('simulator')
        sim = g.procs['simulator']
        # 1. SIGKILL while the flight runs: what is left is the loss bound
        wall_kill = time.monotonic()
        t_kill = probe.sim_ns()
        for n in ('kill_mcap', 'kill_sqlite'):
            procs[n].send_signal(signal.SIGKILL)
        t_kill_after = probe.sim_ns()
        wait_for(lambda: False, 0.3, probe)
        # 2. SIGINT / SIGTERM with the simulator paused (SIGSTOP), so that "the simulator's
        #    time at the signal" is one number: the stamp of the last odom it published,
        #    which the probe has received once its input is quiet
        sim.send_signal(signal.SIGSTOP)
        t_stop = wait_until_quiet(probe)
        procs['int_mcap'].send_signal(signal.SIGINT)
        procs['term_sqlite'].send_signal(signal.SIGTERM)
        rcs = {n: p.wait(timeout=15) for n, p in procs.items()}
        sim.send_signal(signal.SIGCONT)
        assert sim.poll() is None, 'the flight ended before the signals'
    finally:
        if g is not None:
            g.procs['simulator'].send_signal(signal.SIGCONT)
            g.close()
        probe.close()
    assert rcs['int_mcap'] == 0 and rcs['term_sqlite'] == 0, rcs
    assert rcs['kill_mcap'] == -signal.SIGKILL
    for n in ('int_mcap', 'term_sqlite'):
        c = read_bag(bags[n])
        assert c.complete and (bags[n] / 'metadata.yaml').exists()
        assert 'bag closed' in log_of(tmp_path, n)
        last = max(odom_stamp(m.raw) for m in c.on('/odom'))
        # within one control step of the simulator's time at the signal (in fact equal:
        # nothing the recorder had received is dropped when it closes). t_stop is the
        # probe's view of the paused simulator, which may be a step behind a recorder's: a
        # stopped writer cannot repair a sample one reader missed (CI: the probe's last
        # /clock 0.78 s, the recorders' last odom 0.79 s)
        assert t_stop - H_NS <= last <= t_stop + H_NS, (n, last, t_stop)
        stamps = sorted({odom_stamp(m.raw) for m in c.on('/odom')})
        assert stamps == list(range(0, last + 1, H_NS))
    for n in ('kill_mcap', 'kill_sqlite'):
        c = read_bag(bags[n])
        assert not c.complete and not (bags[n] / 'metadata.yaml').exists()
        last = max(header_stamp('nav_msgs/msg/Odometry', m.raw) for m in c.on('/odom'))
        # the loss bound: whatever was received flush_period_s (wall) before the kill is
        # on disk. Checked with 1 s of wall-clock slack for scheduling on a loaded 2-core
        # machine (the flush timer and delivery can be late there); the exact figure is
        # measured by tools/recorder_bench.py, not asserted here.
        t_bound = probe.sim_ns_at(wall_kill - h_flush - 1.0)
        assert t_bound - H_NS <= last, (n, last, t_bound, t_kill)
        # (no upper bound from the probe: in a graph running ~4x real time the probe's own
        # view of the simulation lags the recorder's by several steps under load)
        stamps = sorted({header_stamp('nav_msgs/msg/Odometry', m.raw) for m in c.on('/odom')})
        assert stamps == list(range(0, last + 1, H_NS))     # no hole in what was kept
        fixed = recover_bag(bags[n])
        c2 = read_bag(fixed)
        assert c2.complete and len(c2.messages) == len(c.messages)
        assert sorted((m.topic, m.raw) for m in c2.messages) == \
            sorted((m.topic, m.raw) for m in c.messages)
    from mcap_ros2.reader import read_ros2_messages
    mc = list(read_ros2_messages(str(tmp_path / 'kill_mcap_recovered' /
                                     'kill_mcap_recovered.mcap')))
    assert len(mc) == len(read_bag(bags['kill_mcap']).messages)


def test_unwritable_paths_fail_at_start(tmp_path):
    domain = fresh_domain_id()
    (tmp_path / 'exists').mkdir()
    (tmp_path / 'a_file').write_text('x')
    cases = {
        'exists': (dict(output_dir=str(tmp_path / 'exists')), 'exists already'),
        'under_file': (dict(output_dir=str(tmp_path / 'a_file' / 'bag')), 'not a directory'),
        'in_proc': (dict(output_dir='/proc/qgc_no_such/bag', min_free_mb=0.0),
                    'cannot create the bag'),
        'full': (dict(output_dir=str(tmp_path / 'full'), min_free_mb=1e12), 'MB free'),
        'no_dir': (dict(), 'output_dir: required'),
        'bad_storage': (dict(output_dir=str(tmp_path / 'bs'), storage='rosbag1'),
                        'storage: must be one of'),
    }
    procs = {n: start_recorder(tmp_path, domain, n, **p) for n, (p, _) in cases.items()}
    try:
        rcs = {n: p.wait(timeout=30) for n, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    for n, (p, text) in cases.items():
        log = log_of(tmp_path, n)
        assert rcs[n] == 2, (n, rcs[n], log)
        assert '[recorder] cannot record:' in log and text in log, (n, log)
        assert 'Traceback' not in log, log
    assert not (tmp_path / 'full').exists() and not (tmp_path / 'bs').exists()
    assert list((tmp_path / 'exists').iterdir()) == []


@pytest.mark.slow   # recorded graph runs
def test_disk_filling_up_while_recording_stops_cleanly(tmp_path, fast_discovery):
    """A 1 MB file system fills up mid-recording: the recorder says so, exits 1, and the
    bag keeps what was flushed before (readable as it is)."""
    mnt = tmp_path / 'small'
    mnt.mkdir()
    if subprocess.run(['mount', '-t', 'tmpfs', '-o', 'size=1m', 'tmpfs', str(mnt)],
                      capture_output=True).returncode != 0:
        pytest.skip('cannot mount a small tmpfs here (needs root)')
    domain = fresh_domain_id()
    rec = pub = None
    try:
        rec = start_recorder(tmp_path, domain, 'rec_full', output_dir=str(mnt / 'bag'),
                             min_free_mb=0.5, flush_period_s=0.05)
        from quad_geometric_control.tools.recorder_bench import PUBLISHER
        pub = subprocess.Popen([sys.executable, '-c', PUBLISHER, '1000', '5'],
                               env=graph_env(domain), stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
        rc = rec.wait(timeout=30)
        log = log_of(tmp_path, 'rec_full')
        assert rc == 1, log
        assert 'No space left on device' in log and 'recording stopped' in log, log
        c = read_bag(mnt / 'bag')
        odom = [header_stamp('nav_msgs/msg/Odometry', m.raw) for m in c.on('/odom')]
        # what was flushed before the disk filled is kept and reads back in order: the
        # 1 MB file system holds ~0.5 MB of messages past min_free_mb, some hundred of
        # each of the six topics (their mix and where the last flush fell set the exact
        # count: 99–160 seen), so more than a few dozen odometry messages
        assert len(odom) > 30 and odom == sorted(odom)
    finally:
        for p in (pub, rec):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
        subprocess.run(['umount', '-l', str(mnt)], capture_output=True)
