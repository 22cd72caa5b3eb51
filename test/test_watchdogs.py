"""Every stage input is watched, against real processes on the free-running simulator
(the plant's time runs on whatever the chain does):

* guidance killed mid-helix: position control logs the missing reference within 0.5 s of
  plant time and holds the last reference as a hover point; the vehicle comes to rest
  there instead of flying on with the last rotor command;
* position control killed: attitude control logs it and holds level attitude at hover
  thrust; the vehicle levels and stops accelerating;
* attitude control killed: the mixer (no state to hold) and the simulator (holding the
  last rotor command) log it.

The simulator steps at a fifth of real time (``step_period_s``): what is tested is what
the stages do when the plant's time runs on without an input, not how fast they are.
"""
from __future__ import annotations

import re
import signal

import numpy as np
import pytest

from graph_util import CONFIG, Graph, fresh_domain_id
from test_graph import Probe
from quad_geometric_control.core.params import load_scenario
from quad_geometric_control.ros.wire import conversions as cv

pytestmark = pytest.mark.slow

# the rotor-limited helix: the simulator reads rotor_cmd (with ideal actuators, wrench_cmd)
SCEN = CONFIG / 'paper_helix_rotors.yaml'
GATE = 'odom:4,reference:2'      # the three stages and the probe; position control and probe
H = 0.01
STEP_PERIOD_S = 0.05
# Watchdog lines: "<topic> missing: nothing for 0.31 s (wall time) while odom arrives" and
# "<topic> missing: 0.26 s behind odom (plant time); holding ..."
WALL = re.compile(r'(\w+) (?:missing|stale): nothing for ([\d.]+) s \(wall time\)')
HOLD = re.compile(r'(\w+) missing: ([\d.]+) s behind odom \(plant time\); (.*)')


def _first_report(log: str, topic: str) -> float:
    """Age at the first report of ``topic`` (wall or plant time), s."""
    ages = [float(a) for t, a in WALL.findall(log) if t == topic] + \
        [float(a) for t, a, _ in HOLD.findall(log) if t == topic]
    assert ages, log
    return min(ages)


def _hold(log: str, topic: str) -> tuple[float, str]:
    holds = [(float(a), what) for t, a, what in HOLD.findall(log) if t == topic]
    assert len(holds) == 1, log
    return holds[0]


@pytest.fixture
def graph(tmp_path):
    domain = fresh_domain_id()
    probe = Probe(domain)
    g = Graph(domain, SCEN, tmp_path)
    try:
        g.start_controllers()
        probe.wait_matched()
        # the plant's clock runs on without the chain, at a fifth of real time: five Python
        # processes on two loaded cores keep up with 20 Hz of wall time, not always with 100
        g.start('simulator', 'simulator_node', mode='free_running', duration=60.0,
                step_period_s=STEP_PERIOD_S, start_gate=GATE, start_settle_s=1.0)
        # on the helix: the initial 1.2 m offset has closed
        assert probe.spin_until(lambda: probe.latest_t() >= 4.0, 120.0), g.log('simulator')
        s = probe.odom[max(probe.odom)]
        err = np.linalg.norm(s.b - probe.ref[max(probe.ref)].b)
        assert err < 0.2, f'not tracking before the attack ({err:.2f} m)'
        yield g, probe
    finally:
        g.close()
        probe.close()


def _kill(g, probe, name):
    """SIGKILL a stage; returns the plant time of the last odometry before it."""
    t_kill = probe.latest_t()
    g.procs[name].send_signal(signal.SIGKILL)
    g.procs[name].wait()
    return t_kill


def _track(probe, t_from):
    ts = sorted(t for t in probe.odom if cv.ns_to_s(t) >= t_from)
    return np.array([cv.ns_to_s(t) for t in ts]), [probe.odom[t] for t in ts]


def test_missing_reference_is_logged_and_the_last_one_held(graph):
    g, probe = graph
    timeout = load_scenario(SCEN).flat['shared']['input_timeout_s']
    t_kill = _kill(g, probe, 'guidance')
    hold = probe.ref[max(probe.ref)].b          # the last reference position (NED)
    assert probe.spin_until(lambda: probe.latest_t() >= t_kill + 6.0, 200.0)
    log = g.log('position_control')
    assert _first_report(log, 'reference') <= 0.5
    # the hold starts at the first odometry past input_timeout_s: one step later at most
    age, what = _hold(log, 'reference')
    assert timeout < age <= timeout + H + 1e-9 and what.startswith('holding the last reference')
    # attitude control follows that hold: it never holds level itself
    assert not HOLD.findall(g.log('attitude_control')), g.log('attitude_control')
    t, states = _track(probe, t_kill)
    d = np.array([np.linalg.norm(s.b - hold) for s in states])
    # Bound: until the hold starts (input_timeout_s + a step) the simulator flies the last
    # rotor command (|v| <= 2 m/s on this helix, |a| <= 6 m/s^2: <= 0.7 m); then the
    # position law, nearly critically damped (P = 38 N/m, L_v = 25 N s/m, m = 4.34 kg:
    # omega_n = 2.96 rad/s, zeta = 0.97), overshoots by at most v/(omega_n e) = 0.25 m.
    assert d.max() < 1.5, d.max()
    # and it comes to rest at the hover point (5 s later: e^(-2.9 * 5) of the offset). The
    # probe's last reference may be a step or two older or newer than the one position
    # control holds (<= 2 steps at 2 m/s: 0.04 m)
    rest = t >= t_kill + 5.0
    assert np.all(d[rest] < 0.1), d[rest].max()
    assert max(np.linalg.norm(s.v) for s, r in zip(states, rest) if r) < 0.05


def test_missing_attitude_target_is_logged_and_level_attitude_held(graph):
    g, probe = graph
    timeout = load_scenario(SCEN).flat['shared']['input_timeout_s']
    # attitude control's plant-time hold: 2 x input_timeout_s (position control's hold comes
    # first), plus at most a step
    hold_max = 2.0 * timeout + H + 1e-9
    t_kill = _kill(g, probe, 'position_control')
    v_kill = np.linalg.norm(probe.odom[max(probe.odom)].v)
    assert probe.spin_until(lambda: probe.latest_t() >= t_kill + 4.0, 150.0)
    log = g.log('attitude_control')
    # the first report is the wall-time watch (~input_timeout_s), or, when odometry itself
    # came late in wall time (a loaded machine: the watch then stays quiet), the plant-time
    # hold
    assert _first_report(log, 'attitude_target') <= hold_max
    age, what = _hold(log, 'attitude_target')
    assert age <= hold_max and what.startswith('holding level attitude')
    t, states = _track(probe, t_kill)
    tilt = np.degrees([np.arccos(np.clip(s.R[2, 2], -1.0, 1.0)) for s in states])
    speed = np.array([np.linalg.norm(s.v) for s in states])
    # levelled (from ~30 deg on the helix: < 1 deg within 1.5 s with these gains, offline)
    assert np.all(tilt[t >= t_kill + 3.0] < 2.0), tilt[t >= t_kill + 3.0].max()
    # and not accelerating away: level at hover thrust, the speed stays what it was plus
    # what the thrust left during levelling (offline: +0.5 m/s from 1.3 m/s)
    assert speed.max() < v_kill + 1.5, (speed.max(), v_kill)


def test_missing_wrench_is_logged_by_the_mixer_and_the_simulator(graph):
    g, probe = graph
    t_kill = _kill(g, probe, 'attitude_control')
    assert probe.spin_until(lambda: 'wrench_cmd stale' in g.log('mixer')
                            and 'rotor_cmd stale' in g.log('simulator'), 60.0), \
        g.log('mixer') + g.log('simulator')
    assert 'rotor_cmd stale' in g.log('simulator') and 'holding the last command' in \
        g.log('simulator')
    assert probe.latest_t() > t_kill     # the plant's time went on: free running
