"""The simulator's run, ROS-free: one time for one or several plants, stepped in lockstep
or free running, the end of the run (duration, divergence, a refused clock) and its
statistics.

``ros/simulator_node.py`` puts it behind topics (the README's simulator paragraph says
what a user sees); this module decides when to step, and keeps the count. Times: ``k`` is
the step, t_k = k·h; wall times come from ``now`` (steady seconds).
"""
from __future__ import annotations

import time
from dataclasses import replace
from typing import Callable, Sequence

import numpy as np

from .closed_loop import initial_state
from .failsafe import plant_divergence
from .metrics import StepLatency
from .params import fleet_starts
from .plant.vehicle import Plant

EXIT_DIVERGED = 3           # a vehicle left the divergence envelope, or a step failed
EXIT_CLOCK_CONFLICT = 4     # another /clock publisher on the domain before the run started

#: what :meth:`SimLoop.command` and :meth:`SimLoop.tick` ask of the caller
PUBLISH = 'publish'         # publish the state of t_k (a new step, or t_0 again)
END = 'end'                 # the run reached t_N: finish it
DIVERGED = 'diverged'       # a step failed or left the envelope (``diverged`` says why)


class SimLoop:
    """``plants`` (core/plant ``Plant``s, one per namespace in ``names``; '' = a single
    vehicle on its node's own topics) on one time of step ``h`` s, for ``steps`` steps
    (None: endless). ``mode`` is ``lockstep`` (a step once every plant's command for t_k
    is in) or ``free_running`` (a step per :meth:`tick`, with the newest command).
    Commands are (f, τ) with ``ideal`` actuators, else rotor speeds (rad/s), on topic
    ``cmd`` (each plant's: ``cmd_names``). ``envelope`` is (max distance m, max speed m/s,
    max rate rad/s) of core/failsafe.plant_divergence."""

    def __init__(self, plants: Sequence, names: Sequence[str], h: float, steps: int | None,
                 mode: str, ideal: bool, envelope: tuple, cmd: str, retry_s: float = 0.2,
                 warn_after_s: float = 5.0, now: Callable[[], float] = time.monotonic):
        self.plants, self.names, self.cmd = list(plants), list(names), cmd
        self.cmd_names = [f'{ns}/{cmd}' if ns else cmd for ns in self.names]
        self.h, self.h_ns, self.N = h, int(round(h * 1e9)), steps
        self.mode, self.lockstep, self.ideal = mode, mode == 'lockstep', ideal
        self.envelope, self.retry_s, self.warn_after_s = envelope, retry_s, warn_after_s
        self._now = now
        #: each plant's command to step with (lockstep: the one for t_k; free: the newest)
        self.cmds: list = [None] * len(self.plants)
        self.k = 0
        self.done = False
        self.exit_status = 0                # 0, EXIT_DIVERGED or EXIT_CLOCK_CONFLICT
        self.diverged: str | None = None    # why the run ended early
        self.refused: str | None = None
        self.latency = StepLatency()        # state k published → its command received
        self._late_warned = False
        self.t_start_wall: float | None = None
        self.t_end_wall: float | None = None
        self.plant_text = 'plant'   # what describe() says of the plants

    @classmethod
    def from_scenario(cls, sc, cmd: str, now: Callable[[], float] = time.monotonic) -> 'SimLoop':
        """The scenario's simulator: its plant from the scenario's start, or one per
        ``fleet.namespaces`` from ``fleet.initial_positions_ned``; ``simulator.*``."""
        sm, x0 = sc.flat['simulator'], initial_state(sc)
        starts = fleet_starts(sm)
        loop = cls([Plant.from_scenario(sc, replace(x0, b=b0)) for _, b0 in starts],
                   [ns for ns, _ in starts], sc.sim.h, sc.sim.steps if sc.sim.T > 0 else None,
                   sm['mode'], sc.vehicle.actuators == 'ideal',
                   (sm['divergence.max_distance'], sm['divergence.max_speed'],
                    sm['divergence.max_rate']), cmd, sm['retry_s'], sm['warn_after_s'], now)
        loop.plant_text = f'LGVI {sc.sim.integrator}, {sc.vehicle.actuators} actuators'
        return loop

    def describe(self) -> str:
        """The run, one line (mode, step, length, plant, input, fleet)."""
        fleet = (f', fleet of {len(self.names)}: {", ".join(self.names)}'
                 if self.names[0] else '')
        return (f'{self.mode}, h = {self.h} s, '
                f'{"endless" if self.N is None else f"{self.N} steps"}, {self.plant_text} '
                f'(input {self.cmd}){fleet}')

    def t_ns(self, k: int | None = None) -> int:
        return (self.k if k is None else k) * self.h_ns

    @property
    def t_s(self) -> float:
        return self.t_ns() / 1e9

    def published(self) -> None:
        """The state of t_k went out (again)."""
        now = self._now()
        self.latency.published(self.k, now)
        if self.t_start_wall is None:
            self.t_start_wall = now

    def missing(self) -> list[int]:
        """The plants whose command for this step has not come."""
        return [i for i, c in enumerate(self.cmds) if c is None]

    def command(self, i: int, t_ns: int, cmd, gates_open: Callable[[], bool]) -> str | None:
        """Plant ``i``'s command stamped ``t_ns``. Free running: it is the newest (None).
        Lockstep: only the command for t_k counts, at t_0 only once ``gates_open()``; when
        every plant's is in, the fleet steps (PUBLISH or DIVERGED), or at t_N: END."""
        k_msg, rem = divmod(t_ns, self.h_ns)
        if rem == 0 and self.latency.published_at(k_msg) is not None:
            if self.lockstep and k_msg != self.k:
                return None     # an answer to an older, re-published step
            self.latency.answered(k_msg, self._now())
        if not self.lockstep:
            self.cmds[i] = cmd
            return None
        if k_msg != self.k or rem != 0:
            return None
        if self.k == 0 and not gates_open():
            return None         # the caller re-publishes t_0 until the graph is complete
        self.cmds[i] = cmd
        if self.missing():
            return None         # a fleet steps once every vehicle's command for t_k is in
        self._late_warned = False
        if self.k == 0:
            # The run's speed is measured from the graph's first answer: the wait for t_0
            # is discovery and the start gate, not stepping.
            self.t_start_wall = self._now()
        if self.N is not None and self.k >= self.N:
            return END
        stepped = self.step()
        self.cmds = [None] * len(self.plants)
        return PUBLISH if stepped else DIVERGED

    def tick(self, gates_open: Callable[[], bool]) -> str:
        """Free running: one wall-clock tick. At t_0 the run waits (PUBLISH t_0 again) for
        ``gates_open()`` and every plant's first command; then each tick steps."""
        if self.N is not None and self.k >= self.N:
            return END
        if self.k == 0:
            if not gates_open() or self.missing():
                return PUBLISH
            self.t_start_wall = self._now()     # the run's speed from the first step
        return PUBLISH if self.step() else DIVERGED

    def overdue(self) -> tuple[bool, str | None]:
        """Lockstep's wait for t_k's commands: (re-publish t_k: ``retry_s`` passed, a
        warning once the wait exceeds ``warn_after_s``, else None)."""
        published = self.latency.published_at(self.k)
        waited = 0.0 if published is None else self._now() - published
        warn = waited > self.warn_after_s and not self._late_warned
        self._late_warned |= warn
        missing = ', '.join(self.cmd_names[i] for i in self.missing())
        return waited >= self.retry_s, (
            f'lockstep: no {missing} for t = {self.t_s:.3f} s after {waited:.1f} s; '
            'holding (is the controller chain running?)' if warn else None)

    def step(self) -> bool:
        """Every plant to t_k+1 with its command; False (``diverged`` says why, the
        step count stays) if a step fails or leaves the envelope."""
        for name, plant, cmd in zip(self.names, self.plants, self.cmds):
            who = f'{name}: ' if name else ''
            try:
                if self.ideal:
                    f, tau = cmd
                    plant.step(f, tau)
                else:
                    plant.step(None, None, np.square(cmd))
            except (RuntimeError, ValueError) as exc:   # Newton's failure, a non-finite input
                return self._diverge(f'{who}the LGVI step failed: {exc}')
            why = plant_divergence(plant.state, *self.envelope)
            if why is not None:
                return self._diverge(who + why)
        self.k += 1
        return True

    def _diverge(self, why: str) -> bool:
        self.diverged, self.exit_status = why, EXIT_DIVERGED
        return False

    def end(self) -> None:
        self.done = True
        self.t_end_wall = self._now()

    def refuse(self, why: str) -> None:
        """The run does not start (another clock): EXIT_CLOCK_CONFLICT."""
        self.refused, self.exit_status, self.done = why, EXIT_CLOCK_CONFLICT, True

    def stats(self) -> dict:
        end = self.t_end_wall if self.t_end_wall is not None else self._now()
        wall = (end - self.t_start_wall) if self.t_start_wall is not None else 0.0
        sim_t = self.t_s
        out = {'mode': self.mode, 'steps': self.k, 'h_s': self.h, 'sim_time_s': sim_t,
               'wall_time_s': wall, 'realtime_factor': sim_t / wall if wall > 0 else None}
        if self.names[0]:
            out['vehicles'] = list(self.names)
        if self.refused is not None:
            out['refused'] = self.refused
        if self.diverged is not None:
            out['diverged'] = self.diverged
        out.update(self.latency.stats())
        return out

    def summary(self) -> str:
        """Speed and odom → command latency, one line."""
        s = self.stats()
        rt = s['realtime_factor']
        txt = f'real-time factor {rt:.2f}' if rt else 'no timing'
        if 'latency_median_ms' in s:
            txt += (f', odom->{self.cmd} latency median {s["latency_median_ms"]:.3f} ms, '
                    f'p99 {s["latency_p99_ms"]:.3f} ms')
        return txt

    def end_line(self) -> str:
        """How the run ended, one line (after :meth:`end`)."""
        if self.diverged is not None:
            return (f'vehicle diverged stepping from t = {self.t_s:.3f} s: {self.diverged}; '
                    'the run ends here (the last odometry is the last good state)')
        return f'run complete: {self.k} steps, t = {self.t_s:.3f} s; {self.summary()}'
