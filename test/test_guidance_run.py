"""core/guidance_run.GuidanceRun, guidance without ROS: where the plan's time starts
(zero, first_odometry, takeoff), Paths held until there is a time to plan from (or the
takeoff is done), rejected beyond planning.max_poses or submitted to the Replanner, and
the lines each event logs."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from quad_geometric_control.core.guidance import PlanEvent
from quad_geometric_control.core.guidance_run import (ANALYTIC_PREVIEW_S, PLANNED_PATH_SAMPLES,
                                                      REJECTED, GuidanceRun,
                                                      guidance_from_scenario, plan_preview)
from quad_geometric_control.core.params import (load_scenario, read_param_file,
                                                scenario_from_flat, validated_groups)
from quad_geometric_control.core.types import RigidBodyState

CONFIG = Path(__file__).resolve().parents[1] / 'config'
HELIX = load_scenario(CONFIG / 'paper_helix.yaml')
WAYPOINTS = load_scenario(CONFIG / 'waypoint_flight.yaml')
WAIT_S = 30.0   # generous: only a hang would reach it


def _with(path, **guidance):
    raw = read_param_file(path)
    raw['guidance'].update(guidance)
    return scenario_from_flat(validated_groups(raw))


def _at_rest(b):
    return RigidBodyState(R=np.eye(3), b=np.asarray(b, float), v=np.zeros(3),
                          Omega=np.zeros(3), t=0.0)


@pytest.fixture
def runs():
    made = []
    yield lambda sc, **kw: made.append(GuidanceRun(sc, **kw)) or made[-1]
    for r in made:
        r.close()


def test_an_analytic_plan_moved_to_t0_is_the_same_plan():
    """sample(t0 + dt) of the moved helix = sample(dt) of the scenario's: t0 + dt − t0 is
    off by at most one ulp of t0 (2e-13 s at 1000 s), × speeds ≲ 3 m/s: 1e-12 m; 1e-9."""
    base, moved = guidance_from_scenario(HELIX), guidance_from_scenario(HELIX, 1000.0)
    for dt in (0.0, 0.37, 2.5):
        np.testing.assert_allclose(moved.sample(1000.0 + dt).b, base.sample(dt).b, atol=1e-9)
    assert not np.allclose(moved.sample(0.37).b, base.sample(0.37).b, atol=1e-3)
    b = plan_preview(base.trajectory, 0.5)
    assert b.shape == (PLANNED_PATH_SAMPLES, 3)
    np.testing.assert_allclose(b[-1], base.sample(0.5 + ANALYTIC_PREVIEW_S).b, atol=1e-12)


def test_first_odometry_starts_the_plan_once_and_zero_never(runs):
    run = runs(_with(CONFIG / 'paper_helix.yaml', **{'trajectory.start': 'first_odometry'}))
    lines, t0 = run.odometry(42_000_000_000, None)
    assert t0 == 42.0 and lines == [('info', 'helix plan starts at the first odometry, '
                                              't = 42.000 s')]
    assert run.replanner.guidance is run.guidance
    ref, events = run.reference(42_250_000_000)
    np.testing.assert_allclose(ref.b, guidance_from_scenario(HELIX).sample(0.25).b, atol=1e-9)
    assert events == [] and run.last_t_ns == 42_250_000_000
    assert run.odometry(42_260_000_000, None) == ([], None)    # once
    zero = runs(HELIX)
    assert zero.odometry(42_000_000_000, None) == ([], None)
    np.testing.assert_array_equal(zero.reference(42_000_000_000)[0].b,
                                  guidance_from_scenario(HELIX).sample(42.0).b)


def test_a_path_is_held_then_rejected_or_planned_and_takes_over(runs):
    payloads = []
    run = runs(WAYPOINTS, prepare=lambda plan, pts: payloads.append(plan) or 'built')
    hover = run.guidance.trajectory
    path = object()          # opaque to the run
    assert run.path(path, 2, None) == [('info', 'waypoints (2 poses) held until the first '
                                                'odometry gives the time to plan from')]
    run.reference(10_000_000_000)
    assert run.take_pending() is path and run.take_pending() is None
    n = run.guidance.max_poses + 1
    assert run.path(path, n, None) == [('error', f'{REJECTED}waypoints: {n} poses, more '
                                                 f'than planning.max_poses = {n - 1}; split '
                                                 'the Path')]
    b0 = run.guidance.sample(10.0).b
    points = np.array([b0 + [1.0, 0.0, 0.0]])
    ((level, text),) = run.path(path, 1, lambda: (points, None, None))
    assert level == 'info' and text.startswith('waypoints #1 (1 poses): planning, to take over')
    deadline, t_ns, installed = time.monotonic() + WAIT_S, 10_000_000_000, []
    while not installed:
        assert time.monotonic() < deadline, 'the plan never took over'
        if run.replanner._ready is not None:
            t_ns += 10_000_000               # plan time moves only once the plan is ready
        installed = [e for e in run.reference(t_ns)[1] if e.kind == 'installed']
        time.sleep(0.001)
    lines, payload = run.describe(installed[0])
    assert payload == 'built' and payloads[0] is installed[0].plan
    assert lines[0][0] == 'info' and lines[0][1].startswith('new plan #2: 1 waypoints, t = ')
    assert run.guidance.trajectory is not hover
    np.testing.assert_allclose(run.guidance.trajectory.sample(
        run.guidance.trajectory.t_end).b, points[0], atol=1e-9)


def test_the_lines_of_rejected_and_superseded_events(runs):
    run = runs(WAYPOINTS)
    assert run.describe(PlanEvent('rejected', 3, 'waypoints: NaN in pose 1', 1.0)) == (
        [('error', 'waypoints rejected, current plan keeps flying: waypoints: NaN in pose 1')],
        None)
    assert run.describe(PlanEvent('superseded', 3, 'superseded by Path #4', 1.0)) == (
        [('info', 'waypoints #3 superseded by Path #4')], None)
    assert run.describe(PlanEvent('retrying', 3, 'missed', 1.0))[0][0][0] == 'warning'


def test_configure_applies_the_run_time_limits(runs):
    run = runs(WAYPOINTS)
    changed = _with(CONFIG / 'waypoint_flight.yaml', v_max=1.25,
                    **{'planning.lead_s': 0.7, 'planning.max_poses': 7})
    run.configure(changed)
    assert (run.guidance.v_max, run.guidance.max_poses, run.replanner.lead_s) == (1.25, 7, 0.7)


def test_takeoff_starts_at_the_first_odometry_and_holds_paths_until_done(runs):
    run = runs(_with(CONFIG / 'waypoint_flight.yaml', **{'trajectory.start': 'takeoff'}))
    assert run.takeoff_mode and run.takeoff is None
    ground = _at_rest([0.0, 0.0, 0.0])
    lines, t0 = run.odometry(5_000_000_000, ground)
    assert t0 is None and run.takeoff is not None
    assert run.guidance.trajectory is run.takeoff and run.taking_off
    # the hover point is min_height above the ground point: no shift, nothing to say
    assert lines == []
    # the takeoff holds the vehicle's first position until the bridge says it follows
    np.testing.assert_allclose(run.reference(5_010_000_000)[0].b, ground.b, atol=1e-12)
    run.reference(5_020_000_000)
    path = object()
    assert run.path(path, 2, None) == [('info', 'waypoints (2 poses) held until the '
                                                'takeoff is done')]
    assert run.take_pending() is None and run.pending is path
    # the bridge says the vehicle follows: climb, settle, join, on the plan, then the Path
    run.vehicle_active = True
    said, t_ns = [], 5_030_000_000
    while run.taking_off and t_ns < 60_000_000_000:
        said += run.odometry(t_ns, _at_rest(run.reference(t_ns)[0].b))[0]
        t_ns += 10_000_000
    assert [text.split(':')[1].strip() for _, text in said] == \
        ['climb', 'settle', 'join', 'plan'], said
    assert run.take_pending() is path and run.pending is None
