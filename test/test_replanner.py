"""Tests of core.guidance.Replanner (issue 13 item 3): planning runs on a worker thread,
the caller's thread never waits for it, the plan takes over at its switch time from the
reference state there (continuous), a late plan is rejected, a newer Path supersedes.

The caller's thread is this test, stepping plan time by hand; "never waits" is checked by
behaviour: the test steps on while the worker is held inside planning by an Event it
controls (if a step waited for planning, the test would stop at that step).
"""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from quad_geometric_control.core.guidance import Guidance, Replanner
from quad_geometric_control.core.planning import PlanRejected
from quad_geometric_control.core.trajectory import HoverTrajectory, WaypointTrajectory

HOVER = np.array([0.0, 0.0, -1.0])
H = 0.01
WAIT_S = 30.0   # generous: only a hang would reach it


def flying_guidance():
    """Guidance flying a 6 m leg (so the switch happens while moving)."""
    g = Guidance(HoverTrajectory(HOVER), 2.0, 3.0, a_vehicle=9.0)
    g.replan(np.array([HOVER + [6.0, 0.0, 0.0]]), None, None, 0.0)
    return g


def wait_for(pred, what):
    deadline = time.monotonic() + WAIT_S
    while not pred():
        assert time.monotonic() < deadline, what
        time.sleep(0.002)


def test_the_caller_steps_on_while_planning_runs_and_the_switch_is_continuous():
    g = flying_guidance()
    old = g.trajectory
    rp = Replanner(g, lead_s=0.5)
    gate, entered = threading.Event(), threading.Event()

    def read():
        entered.set()
        assert gate.wait(WAIT_S)
        return np.array([HOVER + [3.0, 3.0, -1.0]]), None, None
    try:
        t = 1.0
        rid, t_switch = rp.submit(read, t, n_poses=1)
        assert t_switch >= t + 0.5
        wait_for(entered.is_set, 'the worker never started')
        refs = []
        for _ in range(20):             # the worker is held inside planning: we step on
            t += H
            assert rp.step(t) == []
            refs.append(g.sample(t))
        assert g.trajectory is old and not rp.idle()
        gate.set()
        wait_for(lambda: rp._ready is not None, 'the plan never became ready')
        events = []
        while t < t_switch + 0.2:
            t = round(t + H, 9)
            events += rp.step(t)
            refs.append(g.sample(t))
        assert [e.kind for e in events] == ['installed'] and events[0].request == rid
        assert g.trajectory is events[0].plan.trajectory
        assert g.trajectory.t_start == pytest.approx(t_switch)
        # continuity at the switch: the new plan starts from the old plan's state there
        a, b = old.sample(t_switch), g.trajectory.sample(t_switch)
        for x, y in ((a.b, b.b), (a.v, b.v), (a.a, b.a), (a.j, b.j)):
            np.testing.assert_allclose(x, y, atol=1e-9)
        # and the sampled reference has no jump: steps bounded by v_max h, a_max h, …
        bs = np.array([r.b for r in refs])
        vs = np.array([r.v for r in refs])
        assert np.max(np.linalg.norm(np.diff(bs, axis=0), axis=1)) <= 2.0 * H * 1.01
        assert np.max(np.linalg.norm(np.diff(vs, axis=0), axis=1)) <= 3.0 * H * 1.01
    finally:
        gate.set()
        rp.close()


def test_a_plan_late_for_its_switch_time_is_planned_again_then_rejected():
    """Late once: planned again for a later switch time (and in force then); late twice:
    rejected, the current plan kept."""
    for late_twice in (False, True):
        g = flying_guidance()
        old = g.trajectory
        rp = Replanner(g, lead_s=0.05)
        gates = [threading.Event(), threading.Event()]
        calls = []

        def read():
            calls.append(1)
            assert gates[len(calls) - 1].wait(WAIT_S)
            return np.array([HOVER + [3.0, 3.0, -1.0]]), None, None
        try:
            t = 1.0
            _, t_switch = rp.submit(read, t, n_poses=1)
            wait_for(lambda: len(calls) == 1, 'the worker never started')
            while t <= t_switch + 2 * H:     # the stamps pass the switch time
                t += H
                rp.step(t)
            gates[0].set()
            events = []
            wait_for(lambda: events.extend(rp.step(t)) or events, 'no event')
            assert events[0].kind == 'retrying' and 'missed its switch time' in events[0].message
            t_switch2 = events[0].t_switch
            assert t_switch2 > t
            wait_for(lambda: len(calls) == 2, 'not planned again')
            if late_twice:
                while t <= t_switch2 + 2 * H:
                    t += H
                    rp.step(t)
            gates[1].set()
            if late_twice:
                events = []
                wait_for(lambda: events.extend(rp.step(t)) or events, 'no event')
                assert events[0].kind == 'rejected' and 'missed its deadline' in events[0].message
                assert g.trajectory is old and rp.idle()
            else:
                wait_for(lambda: rp._ready is not None, 'the retry never became ready')
                events = []
                while t < t_switch2 + H:
                    t += H
                    events += rp.step(t)
                assert [e.kind for e in events] == ['installed']
                assert g.trajectory.t_start == pytest.approx(t_switch2)
        finally:
            for gate in gates:
                gate.set()
            rp.close()


def test_a_newer_path_supersedes_the_pending_one():
    g = flying_guidance()
    rp = Replanner(g, lead_s=0.3)
    gate = threading.Event()

    def slow():
        assert gate.wait(WAIT_S)
        return np.array([HOVER + [3.0, 3.0, -1.0]]), None, None

    def fast():
        return np.array([HOVER + [0.0, 2.0, -1.0]]), None, None
    try:
        first, _ = rp.submit(slow, 1.0, 1)
        second, t_switch = rp.submit(fast, 1.0, 1)
        gate.set()
        events = rp.step(1.0)
        wait_for(lambda: rp._ready is not None, 'the second plan never became ready')
        t = 1.0
        while t < t_switch + 0.5:
            t += H
            events += rp.step(t)
        kinds = {(e.request, e.kind) for e in events}
        assert (first, 'superseded') in kinds and (second, 'installed') in kinds
        assert (first, 'installed') not in kinds
        np.testing.assert_allclose(g.trajectory.sample(g.trajectory.t_end).b,
                                   HOVER + [0.0, 2.0, -1.0], atol=1e-9)
    finally:
        gate.set()
        rp.close()


def test_a_bad_path_is_rejected_on_the_worker_with_its_reason():
    g = flying_guidance()
    old = g.trajectory
    rp = Replanner(g)

    def bad():
        raise ValueError('waypoints.header.frame_id must be \'map\', got \'odom\'')
    try:
        rp.submit(bad, 1.0, 2)
        events, t = [], 1.0
        wait_for(lambda: events.extend(rp.step(t)) or events, 'no event')
        assert events[0].kind == 'rejected' and 'frame_id' in events[0].message
        assert g.trajectory is old
    finally:
        rp.close()


def test_the_lead_grows_with_the_pose_count_and_the_measured_rate():
    from quad_geometric_control.core.guidance import LEAD_SAFETY
    g = flying_guidance()
    rp = Replanner(g, lead_s=0.01)
    try:
        predicted = lambda n: rp._wall_fixed + rp._wall_per_pose * n   # noqa: E731
        assert rp.lead(1) == pytest.approx(LEAD_SAFETY * predicted(1))
        assert rp.lead(1000) > rp.lead(1)
        rp._rate = 6.0             # plan time runs 6x faster than the wall clock
        assert rp.lead(1000) == pytest.approx(6.0 * LEAD_SAFETY * predicted(1000))
        rp.lead_s = 100.0
        assert rp.lead(1000) == 100.0
        # a slow plan raises the model at once, a fast one lowers it slowly
        before = predicted(200)
        rp._learn(200, 5.0 * before)
        assert predicted(200) == pytest.approx(5.0 * before)
        rp._learn(200, 0.0)
        assert 0.5 * 5.0 * before < predicted(200) < 5.0 * before
    finally:
        rp.close()


def test_replan_from_a_timed_path_in_the_past_is_rejected():
    g = flying_guidance()
    with pytest.raises(PlanRejected, match='not after the plan starts'):
        g.plan(np.array([HOVER + [1.0, 0, 0]]), [0.5], None, 1.0)
    assert isinstance(g.trajectory, WaypointTrajectory)
