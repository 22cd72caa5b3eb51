"""Bag analysis tests.

* a bag written from the offline run's own signals (with re-published duplicates, topics
  interleaved out of order and the last step unanswered) gives back the offline log to
  round-off, and its metrics, for both storages;
* a writer killed with SIGKILL leaves exactly what it flushed, readable as it is and
  completed by ``recover_bag``;
* ``qgc-analyze`` on a bag recorded from the ROS graph writes the figures and metrics,
  and the metrics equal the offline runner's for the same scenario.
"""
from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest
from rclpy.serialization import serialize_message

from graph_util import CONFIG, fresh_domain_id
from quad_geometric_control.core.closed_loop import LOG_FIELDS, metrics_from_log, \
    run_closed_loop
from quad_geometric_control.core.laws.mixer import Mixer
from quad_geometric_control.core.params import (load_scenario, read_param_file, scenario_from_flat,
                                               validated_groups)
from quad_geometric_control.core.types import AttitudeTarget, FlatOutput, RigidBodyState
from quad_geometric_control.ros.wire import conversions as cv
from quad_geometric_control.ros.bag import BagSink
from quad_geometric_control.ros.wire import topics as T
from quad_geometric_control.tools.bag_analysis import (AnalysisError, log_from_bag,
                                                       read_bag, recover_bag)
from quad_geometric_control.tools.plots import FIGURES
from test_recorder import fast_discovery, fly, log_of, stop, wait_for  # noqa: F401

SCENARIO = CONFIG / 'paper_helix.yaml'
H_NS = 10_000_000


def _scenario(T: float):
    sc = load_scenario(SCENARIO)
    return replace(sc, sim=replace(sc.sim, T=T))


def _messages_of_offline_run(sc, ns: str = ''):
    """(topic, stamp, message) of every stage output of the offline run, built with the
    same conversions the nodes use, in the order the graph would publish them."""
    log, _ = run_closed_loop(sc)
    out = []
    for k in range(len(log['t'])):
        t_ns = k * H_NS
        state = RigidBodyState(R=log['R'][k], b=log['b'][k], v=log['v'][k],
                               Omega=log['Omega'][k], t=log['t'][k])
        ref = FlatOutput(t=log['t'][k], b=log['b_d'][k], v=log['v_d'][k], a=log['a_d'][k],
                         yaw=float(log['yaw_d'][k]))
        target = AttitudeTarget(R_d=log['R_d'][k], Omega_d=log['Omega_d'][k],
                                dOmega_d=log['dOmega_d'][k], phi_c=log['phi_c'][k], f=0.0,
                                t=log['t'][k])
        out += [(f'{ns}/odom', cv.odom_from_state(state, t_ns)),
                (f'{ns}/reference', cv.reference_msg(ref, t_ns)),
                (f'{ns}/attitude_target',
                 cv.attitude_target_msg(target, ref.b, sc.vehicle.mass, t_ns)),
                (f'{ns}/wrench_cmd', cv.wrench_msg(log['f_cmd'][k], log['tau_cmd'][k], t_ns)),
                (f'{ns}/rotor_cmd', cv.rotor_msg(log['rotor_speed'][k], t_ns))]
    return log, out


def _write_bag(path, storage, msgs, ns=''):
    sink = BagSink(path, storage)
    for t in T.CHAIN + (T.WAYPOINTS,):
        sink.add_topic(f'{ns}/{t.name}', t.type_name, [t.qos])
    for i, (topic, msg) in enumerate(msgs):
        sink.write(topic, i, serialize_message(msg))
    sink.close()


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_bag_of_the_offline_run_gives_back_its_log_and_metrics(tmp_path, storage):
    sc = _scenario(0.5)
    N = sc.sim.steps
    log, msgs = _messages_of_offline_run(sc, '/uav7')
    rng = np.random.default_rng(4)
    # re-published copies (the simulator's retries, a stage answering them from its cache)
    dup = [m for m in msgs[:5]] + [msgs[5 * 7], msgs[5 * 7 + 2], msgs[5 * 7 + 2]]
    # the chain's topics arrive interleaved differently; t_N's rotor_cmd never came
    body = msgs[:-1] + dup
    order = rng.permutation(len(body))
    wp_ned = np.array([[1.0, 0.0, -1.0], [2.0, 1.0, -1.5]])
    wps = cv.path_msg(wp_ned)
    _write_bag(tmp_path / 'b', storage, [body[i] for i in order] + [('/uav7/waypoints', wps)],
               ns='/uav7')
    contents = read_bag(tmp_path / 'b')
    assert contents.complete and contents.storage == storage
    got, info = log_from_bag(contents, sc)
    assert info['namespace'] == '/uav7' and info['rows'] == N      # t_N incomplete: dropped
    assert info['odom_stamps_incomplete'] == 1
    assert info['duplicates_dropped'] == {'/uav7/odom': 2, '/uav7/reference': 1,
                                          '/uav7/attitude_target': 3, '/uav7/wrench_cmd': 1,
                                          '/uav7/rotor_cmd': 1}
    assert all(v == 0 for v in info['duplicates_differing'].values())
    np.testing.assert_allclose(info['waypoints_ned'], wp_ned, atol=1e-12)
    for name in LOG_FIELDS:
        if name == 's_d_branch':
            assert np.all(np.isnan(got[name]))     # not on the wire
            continue
        want = log[name][:N]
        if np.all(np.isnan(want)):                 # rotor_speed_plant: ideal actuators
            assert np.all(np.isnan(got[name])), name
            continue
        scale = max(1.0, float(np.max(np.abs(want))))
        err = float(np.max(np.abs(got[name] - want)))
        assert err <= 1e-12 * scale, (name, err)
    m_bag = metrics_from_log(got, sc.sim.h, N - 1)
    m_off = metrics_from_log({k: v[:N] for k, v in log.items()}, sc.sim.h, N - 1)
    assert m_bag.keys() == m_off.keys()
    for k, v in m_off.items():
        assert (v is None and m_bag[k] is None) or math.isclose(m_bag[k], v, rel_tol=1e-9,
                                                                abs_tol=1e-9), k


def test_bag_replays_the_rotor_model_of_the_simulated_vehicle(tmp_path):
    """With rotors and a 50 ms motor lag the applied wrench is not K ω̄²_cmd: the analysis
    replays the plant's rotor model over the recorded rotor_cmd (from the same hover start)
    and gives back the offline run's rotor speeds and applied wrench to round-off (the
    rotor_cmd velocities are the offline ω̄ to the last bit; squaring them again costs an
    ulp of ω̄² ~ 1e6, so 1e-12 relative)."""
    raw = read_param_file(CONFIG / 'paper_helix_rotors.yaml')
    raw['shared']['vehicle.motor_time_constant'] = 0.05
    sc = scenario_from_flat(validated_groups(raw))
    sc = replace(sc, sim=replace(sc.sim, T=0.3))
    log, msgs = _messages_of_offline_run(sc)
    _write_bag(tmp_path / 'b', 'mcap', msgs)
    got, info = log_from_bag(read_bag(tmp_path / 'b'), sc)
    assert info['rows'] == sc.sim.steps + 1
    lag = np.abs(log['f_applied'] - log['rotor_speed'] ** 2 @ Mixer(sc.vehicle.rotor).K[0])
    assert np.max(lag) > 1.0                          # the lag is visible in the thrust (N)
    for name in ('rotor_speed_plant', 'f_applied', 'tau_applied'):
        scale = max(1.0, float(np.max(np.abs(log[name]))))
        assert np.max(np.abs(got[name] - log[name])) <= 1e-12 * scale, name


def test_missing_topics_and_ambiguous_namespaces_are_named(tmp_path):
    sc = _scenario(0.05)
    _, msgs = _messages_of_offline_run(sc)
    _, msgs2 = _messages_of_offline_run(sc, '/b')
    sink = BagSink(tmp_path / 'two', 'mcap')
    for ns in ('', '/b'):
        for t in T.CHAIN:
            sink.add_topic(f'{ns}/{t.name}', t.type_name, [t.qos])
    for i, (topic, msg) in enumerate(msgs + msgs2):
        sink.write(topic, i, serialize_message(msg))
    sink.close()
    c = read_bag(tmp_path / 'two')
    with pytest.raises(AnalysisError, match='several odom topics'):
        log_from_bag(c, sc)
    assert log_from_bag(c, sc, namespace='b')[1]['rows'] == sc.sim.steps + 1
    _write_bag(tmp_path / 'odom_only', 'mcap', [m for m in msgs if m[0] == '/odom'])
    # metadata lists the topic, but nothing at any stamp answers: say so
    with pytest.raises(AnalysisError, match='no control instant'):
        log_from_bag(read_bag(tmp_path / 'odom_only'), sc)
    with pytest.raises(AnalysisError, match='not a bag directory'):
        read_bag(tmp_path / 'nothing')


KILLED_WRITER = r'''
import sys, time
from rclpy.serialization import serialize_message
from quad_geometric_control.ros.wire import conversions as cv
from quad_geometric_control.ros.bag import BagSink
from quad_geometric_control.ros.wire.topics import ODOM
from quad_geometric_control.core.types import RigidBodyState
import numpy as np
sink = BagSink(sys.argv[1], sys.argv[2])
sink.add_topic('/odom', ODOM.type_name, [ODOM.qos])
s = RigidBodyState(R=np.eye(3), b=np.zeros(3), v=np.zeros(3), Omega=np.zeros(3))
for k in range(3000):
    if k == 2000:
        sink.flush()
        print('flushed', flush=True)
        time.sleep(30)
    sink.write('/odom', k, serialize_message(cv.odom_from_state(s, k * 10_000_000)))
'''


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_sigkill_keeps_what_was_flushed(tmp_path, storage):
    bag = tmp_path / 'killed'
    p = subprocess.Popen([sys.executable, '-c', KILLED_WRITER, str(bag), storage],
                         stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == 'flushed'
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=10)
    c = read_bag(bag)
    assert not c.complete
    assert [m.t_ns for m in c.on('/odom')] == list(range(2000))   # all flushed, in order
    fixed = recover_bag(bag, tmp_path / 'fixed')
    from rosbags.rosbag2 import Reader
    with Reader(fixed) as r:
        assert r.message_count == 2000
        assert [c.msgtype for c in r.connections] == ['nav_msgs/msg/Odometry']
        qos = r.connections[0].ext.offered_qos_profiles[0]
        # the profile the writer offered, as it was registered (the graph's odom writer)
        assert qos.reliability.name == 'RELIABLE' and qos.depth == T.ODOM.qos.depth
    if storage == 'mcap':
        from mcap_ros2.reader import read_ros2_messages
        assert sum(1 for _ in read_ros2_messages(str(fixed / 'fixed.mcap'))) == 2000


@pytest.mark.slow   # a recorded bring-up
def test_analyze_a_recorded_flight_equals_the_offline_run(tmp_path, fast_discovery):
    duration = 1.0
    sc = _scenario(duration)
    _, m_off = run_closed_loop(sc)
    domain = fresh_domain_id()
    bag, bag_sql = tmp_path / 'bag', tmp_path / 'bag_sql'
    g = None
    try:
        g, procs = fly(tmp_path, domain, {
            'rec': dict(output_dir=str(bag)),
            'rec_sql': dict(output_dir=str(bag_sql), storage='sqlite3')}, duration,
            scenario=SCENARIO)
        sim = g.procs['simulator']
        assert wait_for(lambda: sim.poll() is not None, 60.0), g.log('simulator')
        assert sim.returncode == 0, g.log('simulator')
        time.sleep(1.0)     # the recorders are not in the loop: let the last messages land
        for n, p in procs.items():
            assert stop(p) == 0, log_of(tmp_path, n)
    finally:
        if g is not None:
            g.close()
    out = tmp_path / 'analysis'
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, '-m', 'quad_geometric_control.tools.analyze_cli',
                        str(bag), '--out', str(out), '--scenario', str(SCENARIO)],
                       capture_output=True, text=True, timeout=120)
    t_analyze = time.monotonic() - t0
    assert r.returncode == 0, r.stderr
    assert str(out / 'metrics.json') in r.stdout and str(out / FIGURES[0]) in r.stdout
    for f in FIGURES:
        data = (out / f).read_bytes()
        assert data[:8] == b'\x89PNG\r\n\x1a\n' and len(data) > 10_000, f
    m_bag = json.loads((out / 'metrics.json').read_text())
    info = json.loads((out / 'bag_info.json').read_text())
    assert info['rows'] == sc.sim.steps + 1 and info['odom_stamps_incomplete'] == 0
    assert m_bag['bag_complete'] is True and m_bag['steps'] == sc.sim.steps
    # the graph run is the offline run: the same metrics, to round-off (the wire is ENU/
    # FLU float64, so the conversions cost a few ulp)
    assert set(m_off) <= set(m_bag)
    for k, v in m_off.items():
        if v is None:
            assert m_bag[k] is None, k
        else:
            assert math.isclose(m_bag[k], v, rel_tol=1e-6, abs_tol=1e-6), (k, m_bag[k], v)
    # the sqlite3 bag of the same flight gives the same analysis (no plots, in process)
    from quad_geometric_control.tools.bag_analysis import analyze_bag
    m_sql = analyze_bag(bag_sql, tmp_path / 'analysis_sql', scenario=sc, plots=False)
    assert {k: m_sql[k] for k in m_off} == {k: m_bag[k] for k in m_off}
    # (how long the analysis takes is a benchmark figure, not asserted: 10 s quiet, 77 s
    # on a loaded 2-core machine)
    print(f'\nqgc-analyze of a {duration} s flight: {t_analyze:.1f} s')


def test_a_bag_is_read_in_the_world_frame_of_its_scenario(tmp_path):
    """A graph that flew with world_frame: odom records every world-frame message in odom:
    the analysis reads it with that scenario, and names the frames when the scenario
    given says map."""
    sc = _scenario(0.05)
    odom_sc = replace(sc, flat={**sc.flat, 'shared': {**sc.flat['shared'],
                                                       'world_frame': 'odom'}})
    log, msgs = _messages_of_offline_run(sc)
    for _, m in msgs:
        if m.header.frame_id == 'map':
            m.header.frame_id = 'odom'
    _write_bag(tmp_path / 'b', 'mcap', msgs)
    contents = read_bag(tmp_path / 'b')
    got, info = log_from_bag(contents, odom_sc)
    assert info['rows'] == sc.sim.steps + 1
    np.testing.assert_allclose(got['b'], log['b'], rtol=0, atol=1e-15)
    with pytest.raises(AnalysisError, match=r"odom\.header\.frame_id must be 'map', got 'odom'"
                                            r".*world_frame is 'map'"):
        log_from_bag(contents, sc)
