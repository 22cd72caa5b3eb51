"""core/sim_loop.SimLoop, the simulator's stepping without ROS: lockstep waits for every
vehicle's command for t_k (and for the start gate at t_0), free running holds the newest
command, the run ends at t_N or when a vehicle diverges, and the wait and the statistics
are reported. Plants are the real core/plant ``Plant``s; wall time is a fake clock."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from quad_geometric_control.core.closed_loop import initial_state
from quad_geometric_control.core.params import load_scenario
from quad_geometric_control.core.plant.vehicle import Plant
from quad_geometric_control.core.sim_loop import (DIVERGED, END, EXIT_CLOCK_CONFLICT,
                                                  EXIT_DIVERGED, PUBLISH, SimLoop)

CONFIG = Path(__file__).resolve().parents[1] / 'config'
SC = load_scenario(CONFIG / 'paper_helix.yaml')     # ideal actuators: commands are (f, τ)
H_NS = 10_000_000                                   # h = 0.01 s
WIDE = (1e3, 1e2, 50.0)                             # the shipped divergence envelope
CMD = (45.0, np.array([0.02, -0.01, 0.005]))


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _plants(n):
    x0 = initial_state(SC)
    return [Plant.from_scenario(SC, replace(x0, b=x0.b + [2.0 * i, 0.0, 0.0]))
            for i in range(n)]


def _loop(n=1, steps=None, mode='lockstep', envelope=WIDE, clock=None):
    names = [f'/uav{i + 1}' for i in range(n)] if n > 1 else ['']
    return SimLoop(_plants(n), names, SC.sim.h, steps, mode, True, envelope, 'wrench_cmd',
                   retry_s=0.2, warn_after_s=5.0, now=clock or FakeClock())


def _is_open():
    return True


def test_lockstep_fleet_steps_once_every_command_for_t_k_is_in():
    loop, ref = _loop(n=2), _plants(2)
    loop.published()
    assert loop.command(0, 0, CMD, _is_open) is None       # /uav2's is still missing
    assert loop.k == 0 and loop.missing() == [1]
    assert loop.command(1, 0, CMD, _is_open) == PUBLISH
    for p in ref:
        p.step(*CMD)
    assert loop.k == 1 and loop.cmds == [None, None]
    for got, want in zip(loop.plants, ref):                 # the same Plant.step: exact
        np.testing.assert_array_equal(got.state.b, want.state.b)
        np.testing.assert_array_equal(got.state.R, want.state.R)
    assert np.linalg.norm(loop.plants[0].state.v - SC.sim.v0) > 1e-4   # it moved
    loop.published()
    # an answer to the re-published t_0, and a stamp between steps, change nothing
    assert loop.command(0, 0, CMD, _is_open) is None
    assert loop.command(0, H_NS + 1, CMD, _is_open) is None
    assert loop.cmds == [None, None] and loop.k == 1


def test_lockstep_holds_t0_until_the_gate_opens_and_ends_at_t_N():
    clock = FakeClock()
    loop = _loop(steps=2, clock=clock)
    loop.published()
    assert loop.command(0, 0, CMD, lambda: False) is None  # gate closed: not even kept
    assert loop.cmds == [None] and loop.k == 0
    clock.t += 3.0                                          # discovery is not stepping
    assert loop.command(0, 0, CMD, _is_open) == PUBLISH
    assert loop.t_start_wall == clock.t
    for k in (1, 2):
        loop.published()
        clock.t += 0.01
        got = loop.command(0, k * H_NS, CMD, _is_open)
        assert got == (PUBLISH if k == 1 else END)
    assert loop.k == 2 and loop.t_s == pytest.approx(0.02)
    loop.end()
    s = loop.stats()
    assert s['steps'] == 2 and 'vehicles' not in s and 'diverged' not in s
    assert s['wall_time_s'] == pytest.approx(0.02)          # from the first answer on
    assert s['realtime_factor'] == pytest.approx(1.0)
    assert s['latency_samples'] == 2                        # step 0's wait is not counted
    assert loop.end_line().startswith('run complete: 2 steps, t = 0.020 s; real-time factor')


def test_a_vehicle_leaving_the_envelope_ends_the_run_with_the_reason():
    loop = _loop(n=2, envelope=(1e3, 1e-6, 50.0))           # any speed is too fast
    loop.published()
    loop.command(0, 0, CMD, _is_open)
    assert loop.command(1, 0, CMD, _is_open) == DIVERGED
    assert loop.k == 0 and loop.exit_status == EXIT_DIVERGED
    assert loop.diverged.startswith('/uav1: the vehicle moves at')    # the first one
    assert 'divergence.max_speed' in loop.diverged
    loop.end()
    assert loop.done and loop.stats()['diverged'] == loop.diverged
    assert loop.end_line().startswith('vehicle diverged stepping from t = 0.000 s: /uav1:')


def test_free_running_waits_for_the_first_commands_then_holds_the_newest():
    loop, ref = _loop(n=2, steps=3, mode='free_running'), _plants(2)
    loop.published()
    assert loop.tick(_is_open) == PUBLISH and loop.k == 0   # no command yet: t_0 again
    assert loop.command(0, 0, CMD, _is_open) is None
    assert loop.tick(_is_open) == PUBLISH and loop.k == 0   # /uav2's still missing
    loop.command(1, 0, CMD, _is_open)
    assert loop.tick(lambda: False) == PUBLISH and loop.k == 0   # the gate holds t_0
    assert loop.tick(_is_open) == PUBLISH and loop.k == 1
    assert loop.tick(_is_open) == PUBLISH and loop.k == 2   # the same command again
    for p in ref:
        p.step(*CMD)
        p.step(*CMD)
    np.testing.assert_array_equal(loop.plants[1].state.b, ref[1].state.b)
    loop.tick(_is_open)
    assert loop.tick(_is_open) == END and loop.k == 3


def test_overdue_republishes_each_retry_and_warns_once_per_step():
    clock = FakeClock()
    loop = _loop(n=2, clock=clock)
    loop.published()
    assert loop.overdue() == (False, None)
    clock.t += 0.2
    assert loop.overdue() == (True, None)
    loop.command(0, 0, CMD, _is_open)
    clock.t += 5.0
    again, late = loop.overdue()
    assert again and late == ('lockstep: no /uav2/wrench_cmd for t = 0.000 s after 5.2 s; '
                              'holding (is the controller chain running?)')
    assert loop.overdue() == (True, None)                   # once
    loop.command(1, 0, CMD, _is_open)                       # the step re-arms it
    loop.published()
    clock.t += 6.0
    assert 'no /uav1/wrench_cmd, /uav2/wrench_cmd for t = 0.010 s' in loop.overdue()[1]


def test_refusal_and_the_scenario_constructor():
    loop = SimLoop.from_scenario(SC, 'wrench_cmd')
    assert loop.N == SC.sim.steps and loop.names == [''] and loop.cmd_names == ['wrench_cmd']
    assert loop.describe() == ('lockstep, h = 0.01 s, 500 steps, LGVI explicit, ideal '
                               'actuators (input wrench_cmd)')
    np.testing.assert_array_equal(loop.plants[0].state.b, initial_state(SC).b)
    loop.refuse('another /clock publisher on the domain')
    assert loop.done and loop.exit_status == EXIT_CLOCK_CONFLICT
    assert loop.stats()['refused'] == 'another /clock publisher on the domain'
