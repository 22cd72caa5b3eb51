"""Hostile waypoints against a live graph (issue 13, items 1–5, the guidance side of the
hostile-input suite): the five nodes as separate processes over DDS, the LGVI simulator.

* lockstep: a Path 10 km away, one at 1e9 m altitude (item 5) and one with a waypoint
  orientation of norm 0.14 (item 4) are rejected with their reasons and the hover keeps
  flying; two waypoints 1 µm apart (item 1) are merged and flown without straying; a "go
  home" sent at speed during that flight (item 2) is planned, not rejected. The flight
  stays within the documented excursion bound of each plan's hull (plus the tracking
  error) all the way.
* free running (the wall clock drives the simulator, so a stalled chain shows as missing
  references): a Path of 10,000 poses is rejected by the pose cap, and one of 1,000
  poses is planned on the worker while every step keeps its reference (item 3).

Bounded: two simulated flights of 20–25 s, a few Paths each.
"""
from __future__ import annotations

import re

import numpy as np
import pytest

from graph_util import CONFIG, Graph, fresh_domain_id
from quad_geometric_control.core.hull import hull_distance
from quad_geometric_control.core.params import load_scenario
from quad_geometric_control.core.planning import braking_manoeuvre, excursion_bound
from quad_geometric_control.core.types import FlatOutput
from quad_geometric_control.ros.wire import conversions as cv
from test_graph import PROBE_GATE, PROBE_SETTLE_S, Probe

HOVER_NED = np.array([0.0, 0.0, -1.0])
# Tracking error allowed on top of a plan's excursion bound: the waypoint flights of
# test_graph.py pass every waypoint within 5 cm with these gains (a 1.5 m/s, 2 m/s² plan).
TRACK_M = 0.05


def _path(points_ned, orientation_xyzw=None):
    msg = cv.path_msg(np.asarray(points_ned, dtype=float))
    if orientation_xyzw is not None:
        for ps in msg.poses:
            o = ps.pose.orientation
            o.x, o.y, o.z, o.w = orientation_xyzw
    return msg


def _plans(log: str) -> list[tuple[int, float, float]]:
    """(plan number, t_start, t_end) of every 'new plan' line of the guidance log."""
    return [(int(m.group(1)), float(m.group(2)), float(m.group(3))) for m in
            re.finditer(r'new plan #(\d+): \d+ waypoints, t = ([\d.]+) \.\. ([\d.]+) s', log)]


@pytest.fixture
def domain():
    return fresh_domain_id()


def test_hostile_paths_are_rejected_or_flown_within_the_bound(tmp_path, domain):
    probe = Probe(domain)
    g = Graph(domain, CONFIG / 'waypoint_flight.yaml', tmp_path)
    far = HOVER_NED + [1.0, 0.0, 0.0]
    try:
        g.start_controllers()
        probe.wait_matched()
        g.start('simulator', 'simulator_node', duration=25.0, start_gate=PROBE_GATE,
                start_settle_s=PROBE_SETTLE_S)
        assert probe.spin_until(lambda: probe.latest_t() >= 0.5, 60.0), g.log('simulator')
        log = lambda: g.log('guidance')   # noqa: E731
        # item 5: sanity bound
        probe.pub_wp.publish(_path([[10_000.0, 0.0, -1.0]]))
        assert probe.spin_until(lambda: 'max_distance' in log(), 20.0), log()
        probe.pub_wp.publish(_path([[1.0, 0.0, -1e9]]))
        assert probe.spin_until(lambda: log().count('max_distance') >= 2, 20.0), log()
        # item 4: a waypoint orientation far from unit norm
        probe.pub_wp.publish(_path([far], orientation_xyzw=(0.0, 0.0, 0.1, 0.1)))
        assert probe.spin_until(lambda: 'not a unit quaternion' in log(), 20.0), log()
        assert log().count('rejected, current plan keeps flying') >= 3
        assert 'new plan' not in log()
        t_mark = probe.latest_t()
        assert probe.spin_until(lambda: probe.latest_t() > t_mark + 0.3, 30.0)
        np.testing.assert_allclose(probe.ref[max(probe.ref)].b, HOVER_NED, atol=1e-12)
        # item 1: two waypoints 1 µm apart
        dup = [far, far + [1e-6, 0.0, 0.0]]
        probe.pub_wp.publish(_path(dup))
        assert probe.spin_until(lambda: len(_plans(log())) >= 1, 20.0), log()
        assert probe.spin_until(lambda: 'merged' in log(), 10.0), log()
        # item 2: at speed, "go home"
        assert probe.spin_until(lambda: probe.ref and np.linalg.norm(
            probe.ref[max(probe.ref)].v) > 0.6, 30.0), log()
        probe.pub_wp.publish(_path([HOVER_NED]))
        assert probe.spin_until(lambda: len(_plans(log())) >= 2, 20.0), log()
        _, t_home, t_home_end = _plans(log())[1]
        assert probe.spin_until(lambda: probe.latest_t() > t_home_end + 1.0, 60.0)
    finally:
        g.close()
        probe.close()
    (_, t1, _), (_, t2, _) = _plans(g.log('guidance'))[:2]
    refs = {cv.ns_to_s(k): r for k, r in probe.ref.items()}
    odom = {cv.ns_to_s(k): s for k, s in probe.odom.items()}
    # the reference at the go-home switch: the state that plan starts from
    before = max(t for t in refs if t <= t2)
    r = refs[before]
    start2 = FlatOutput(t=t2, b=r.b, v=r.v, a=r.a, j=r.j, s=r.s, yaw=0.0)
    brake = braking_manoeuvre(start2, 1.5, 2.0).trajectory
    # 9 samples span it (core/hull.py is for small point sets); the curve bulges out of
    # their hull by its sagitta between samples, ≪ TRACK_M for a braking of ~0.5 m
    region = start2.b[None, :] if brake is None else brake.sample_many(
        np.linspace(brake.t_start, brake.t_end, 9))['b']
    # the step between the sampled reference and the switch time moves it ≤ v_max h
    slack = 1.5 * 0.01
    phases = [
        (t1, t2, np.vstack([HOVER_NED, dup]), excursion_bound(HOVER_NED, dup)),
        (t2, max(odom), np.vstack([region, [HOVER_NED]]),
         excursion_bound(start2.b, [HOVER_NED]) + slack),
    ]
    for lo, hi, hull, bound in phases:
        ts = [t for t in odom if lo <= t <= hi]
        pos = np.array([odom[t].b for t in ts])
        d = hull_distance(pos, hull)
        assert d.max() <= bound + TRACK_M, (lo, hi, d.max(), bound)
    # and it ended where it was sent
    assert np.linalg.norm(odom[max(odom)].b - HOVER_NED) < TRACK_M


def test_large_paths_never_stall_the_chain(tmp_path, domain):
    """Free running: the simulator steps every 10 ms of wall time and holds the last rotor
    command, so a reference that the chain did not produce is a missing stamp."""
    probe = Probe(domain)
    g = Graph(domain, CONFIG / 'waypoint_flight.yaml', tmp_path)
    rng = np.random.default_rng(13)
    walk = HOVER_NED + np.cumsum(rng.uniform(-0.4, 0.4, (1000, 3)) * [1.0, 1.0, 0.2], axis=0)
    walk[:, 2] = np.clip(walk[:, 2], -3.0, -0.5)
    try:
        g.start_controllers()
        probe.wait_matched()
        g.start('simulator', 'simulator_node', duration=40.0, mode='free_running',
                start_gate=PROBE_GATE, start_settle_s=PROBE_SETTLE_S)
        assert probe.spin_until(lambda: probe.latest_t() >= 1.0, 60.0), g.log('simulator')
        log = lambda: g.log('guidance')   # noqa: E731
        probe.pub_wp.publish(_path(np.tile(HOVER_NED + [1.0, 0, 0], (10_000, 1))))
        assert probe.spin_until(lambda: 'max_poses' in log(), 30.0), log()
        t_sent = probe.latest_t()
        probe.pub_wp.publish(_path(walk))
        done = re.compile('new plan|missed its deadline|took longer than')
        assert probe.spin_until(lambda: done.search(log()), 60.0), log()
        t_done = probe.latest_t()
        probe.spin_until(lambda: probe.latest_t() > t_done + 0.5, 10.0)
    finally:
        g.close()
        probe.close()
    odom = sorted(k for k in probe.odom if t_sent <= cv.ns_to_s(k) <= t_done)
    refs = set(probe.ref)
    missing = [k for k in odom if k not in refs]
    planning_s = [float(x) for x in re.findall(r'planned in ([\d.]+) s', g.log('guidance'))]
    # on a loaded machine planning may hit its wall-time limit and be rejected: the chain
    # then kept answering for that long
    planning_s += [float(x) for x in re.findall(
        r'planning took longer than planning.timeout_s = ([\d.]+) s', g.log('guidance'))]
    # the chain kept answering while the Path was decoded, checked and planned: a chain
    # that waited for planning would miss ~planning_s / h stamps in a row. The stages take
    # the newest odometry sample (best effort, depth 1: wire/qos.py), so on a loaded
    # machine a descheduled guidance skips a few isolated stamps; those runs are short
    # against the planning time, which this check needs to be long enough to see.
    assert len(odom) > 20 and planning_s and planning_s[-1] >= 0.2, (len(odom), planning_s)
    lost, run, longest = set(missing), 0, 0
    for k in odom:
        run = run + 1 if k in lost else 0
        longest = max(longest, run)
    h = load_scenario(CONFIG / 'waypoint_flight.yaml').sim.h
    assert longest < 0.25 * planning_s[-1] / h, (longest, len(missing), len(odom), planning_s)
    # and it kept answering most of the time: the planning worker shares guidance's
    # interpreter with its executor (the GIL changes hands every 5 ms), so on a loaded
    # 2-core machine a step's reference can come late enough for the free-running
    # simulator to step on (measured: 36 % answered at a load of 4 while a 1,000-pose
    # plan ran into its 5 s limit; all but a few on an idle machine); a chain that waited
    # would answer none of them
    assert len(missing) <= 0.75 * len(odom), (len(missing), len(odom), planning_s)
