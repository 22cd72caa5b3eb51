"""LGVI simulator node: the plant, and the owner of time in simulation.

Publishes ``/clock`` (rosgraph_msgs/Clock), ``odom`` (nav_msgs/Odometry, ENU/FLU, in
``world_frame``: map or odom) and, with ``publish_tf`` where tf2_msgs exists, the same pose
as ``world_frame → base_link`` on ``/tf`` (ros/odom_tf.py); subscribes ``rotor_cmd``
(sensor_msgs/JointState) or, with ideal actuators, ``wrench_cmd``
(geometry_msgs/WrenchStamped). The scenario's plant (core/plant) turns the
command into the wrench (rotors: u = K ⟨ω̄²⟩ through the motor model, eq. 44) and advances
the state by the LGVI (eq. 45, core/plant/lgvi.py).

Modes (parameter ``mode``):

* ``lockstep`` (default): publish /clock and odom stamped t_k, wait for the rotor_cmd
  stamped t_k, integrate to t_k+1, repeat. The run is deterministic and as fast as the
  graph allows, and equals ``core.closed_loop`` to round-off. While waiting, odom t_k is
  re-published every ``retry_s`` (a subscriber may not have matched yet at start-up; the
  stages answer a repeated stamp from their cache), and a warning is logged once the
  command is ``warn_after_s`` late — the simulator holds, it does not crash.
* ``free_running``: step on the wall clock every h, applying the newest command
  (zero-order hold; when none has come for ``input_timeout_s`` the log says so), from
  the first command after the start gate opened (until then t_0 is re-published).
  Measures the odom → command latency of the chain.

The plant is the scenario's (core/plant ``Plant``, the one the offline loop steps): ideal
actuators take ``wrench_cmd`` (f, τ drive the body exactly, eqs. 41–45), rotors take
``rotor_cmd`` (speed limits, motor lag, eq. 44).

With ``duration`` > 0 the run ends after the command for t_N (N = duration/h) arrives (or
at t_N in free-running mode); with ``exit_at_end`` the node then exits, so a bring-up can
stop the graph. ``stats_file`` receives a JSON summary on exit.

Several vehicles, one clock (``fleet.namespaces``, e.g. ``[uav1, uav2]``): the node flies one
plant per namespace — odom and the command topic of each in its namespace
(``/uav1/odom``, ``/uav1/rotor_cmd``), its start ``fleet.initial_positions_ned`` — and
publishes one ``/clock`` for all, as Gazebo does for a fleet. Lockstep steps every vehicle
to t_k+1 once each one's command for t_k has come; the start gate holds t_0 until it is
complete in every namespace; free-running steps them all on one wall-clock tick. Each
vehicle's TF child frame carries its namespace (``uav1/base_link``; its odometry says
``base_link``), so one RViz shows the whole fleet.

One clock authority per domain: a second ``/clock`` publisher seen while the run is still
at t_0 is refused — an error naming the publishers, exit status 4 — so a second simulator
started on a domain whose clock is taken stops instead of interleaving two clocks for
every node with ``use_sim_time``; one that appears during a run is logged as an error
once and the run goes on (it keeps flying its vehicles).

A vehicle that leaves the envelope of ``divergence.*`` (distance from the origin, speed,
body rate: core/failsafe.plant_divergence), or a step the LGVI cannot take (its Newton
solve fails), ends the run at once: one error line with the time and the reason, no
further step or odometry (the last odometry is the last good state), ``diverged`` in the
statistics and, with ``exit_at_end``, exit status 3 — a recorder keeps what it recorded.
In a fleet the first vehicle to leave it ends the run for all (they share one time).
"""
from __future__ import annotations

import json
import sys
from dataclasses import dataclass, replace

import numpy as np
from rclpy.clock import Clock, ClockType
from rosgraph_msgs.msg import Clock as ClockMsg

from ..core.closed_loop import initial_state
from ..core.failsafe import plant_divergence
from ..core.plant.vehicle import Plant
from ..core.metrics import StepLatency
from ..core.params import fleet_starts
from .clock_authority import ClockAuthority
from .odom_tf import OdomTf
from .params import QgcNode
from .runtime import run_node, wall_now
from .stamp_join import InputWatch, start_watchdog, take
from .start_gate import StartGate
from .wire import cdr
from .wire import conversions as cv
from .wire import topics as T

EXIT_DIVERGED = 3           # the vehicle left the divergence envelope, or a step failed
EXIT_CLOCK_CONFLICT = 4     # another /clock publisher on the domain before the run started


@dataclass
class _Vehicle:
    """One simulated vehicle of the node: its namespace ('' = the node's own topics), the
    scenario's plant from its start, its odom publisher, start gate and command watch, and
    the command to step with (lockstep: the one for t_k; free-running: the newest)."""

    namespace: str
    plant: Plant
    pub_odom: object
    gate: StartGate
    cmd_name: str
    cmd: object = None
    watch: InputWatch | None = None


class SimulatorNode(QgcNode):
    def __init__(self, **kwargs):
        super().__init__('simulator', wall_clock=True, **kwargs)
        sc = self.scenario
        sm = sc.flat['simulator']
        self.mode = sm['mode']
        self.h_ns = int(round(sc.sim.h * 1e9))
        self.N = sc.sim.steps if sc.sim.T > 0 else None
        # the scenario's simulated vehicle(s) (core/plant: actuators, disturbances, model
        # error, odometry model), the same Plant the offline loop steps; ideal actuators
        # take the wrench, rotors the speeds
        self.ideal = sc.vehicle.actuators == 'ideal'
        self._cmd, self._convert = ((T.WRENCH_CMD, cv.wrench_from_msg) if self.ideal
                                    else (T.ROTOR_CMD, cv.rotor_speeds_from_msg))
        self.k = 0
        self.done = False
        self.retry_s = sm['retry_s']
        self.warn_after_s = sm['warn_after_s']
        self.exit_at_end = sm['exit_at_end']
        self.linger_s = sm['linger_s']
        self.stats_file = sm['stats_file']
        self._envelope = (sm['divergence.max_distance'], sm['divergence.max_speed'],
                          sm['divergence.max_rate'])
        #: the process's exit status (run_node returns it): 0, or EXIT_DIVERGED
        self.exit_status = 0
        self.diverged: str | None = None
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.latency = StepLatency()    # odom k published → its command received (wall)
        self._late_warned = False
        self._t_start_wall = None
        self._t_end_wall = None

        self.pub_clock = T.publisher(self, T.CLOCK)
        self._world_frame = sc.flat['shared']['world_frame']
        self._tf = OdomTf(self, sc.flat['shared']['publish_tf'])
        self._decode = self._cmd.decode
        x0 = initial_state(sc)
        self.vehicles: list[_Vehicle] = []
        for ns, b0 in fleet_starts(sm):
            # one vehicle on the node's relative topics, or each fleet vehicle in its own
            # namespace (absolute names)
            name = (lambda topic, ns=ns: f'{ns}/{topic}' if ns else None)
            pub = T.publisher(self, T.ODOM, name=name(T.ODOM.name))
            v = _Vehicle(ns, Plant.from_scenario(sc, replace(x0, b=b0)), pub,
                         StartGate(self, pub, sm['start_gate'], sm['start_settle_s'],
                                   namespace=ns or None),
                         name(self._cmd.name) or self._cmd.name)
            T.subscription(self, self._cmd, lambda raw, v=v: self._on_command(raw, v),
                           name=name(self._cmd.name), raw=True)  # CDR in and out
            if self.mode != 'lockstep':
                v.watch = InputWatch(self, v.cmd_name, sc.flat['shared']['input_timeout_s'],
                                     'holding the last command')
            self.vehicles.append(v)
        #: the single vehicle's plant (a fleet: the first vehicle's)
        self.plant = self.vehicles[0].plant
        if self.mode == 'lockstep':
            self.create_timer(self.retry_s, self._retry, clock=self._steady)
            self._publish_state()
        else:
            self.create_timer(sm['step_period_s'] or sc.sim.h, self._free_tick,
                              clock=self._steady)
            start_watchdog(self, [v.watch for v in self.vehicles])
        self.clock_authority = ClockAuthority(self, self._steady, lambda: self.k > 0,
                                              lambda: self.done, self._refuse_clock)
        fleet = (f', fleet of {len(self.vehicles)}: '
                 f'{", ".join(v.namespace for v in self.vehicles)}'
                 if self.vehicles[0].namespace else '')
        self.get_logger().info(
            f'simulator ready: {self.mode}, h = {sc.sim.h} s, '
            f'{"endless" if self.N is None else f"{self.N} steps"}, LGVI {sc.sim.integrator}, '
            f'{sc.vehicle.actuators} actuators (input {self._cmd.name}){fleet}')

    # -- time and publishing ------------------------------------------------------------
    def t_ns(self, k: int) -> int:
        return k * self.h_ns

    def _publish_state(self) -> None:
        t_ns = self.t_ns(self.k)
        self.pub_clock.publish(ClockMsg(clock=cv.time_msg(t_ns)))
        for v in self.vehicles:
            odom = cdr.odom(v.plant.odometry, t_ns, self._world_frame)
            v.pub_odom.publish(odom)
            if self._tf.active:
                # the view odom was packed from; a fleet vehicle's child is uav1/base_link
                self._tf.publish(cdr.odometry(odom), v.namespace)
        now = wall_now()
        self.latency.published(self.k, now)
        if self._t_start_wall is None:
            self._t_start_wall = now

    def _step(self) -> bool:
        """Integrate every vehicle to t_k+1 with its command (wrench or rotor speeds);
        False (the run ended) if a step fails or leaves the divergence envelope."""
        for v in self.vehicles:
            who = f'{v.namespace}: ' if v.namespace else ''
            try:
                if self.ideal:
                    f, tau = v.cmd
                    v.plant.step(f, tau)
                else:
                    v.plant.step(None, None, np.square(v.cmd))
            except (RuntimeError, ValueError) as exc:   # Newton's failure, a non-finite input
                return self._diverge(f'{who}the LGVI step failed: {exc}')
            why = plant_divergence(v.plant.state, *self._envelope)
            if why is not None:
                return self._diverge(who + why)
        self.k += 1
        return True

    def _diverge(self, why: str) -> bool:
        self.diverged, self.exit_status = why, EXIT_DIVERGED
        self.get_logger().error(
            f'vehicle diverged stepping from t = {cv.ns_to_s(self.t_ns(self.k)):.3f} s: {why}; '
            'the run ends here (the last odometry is the last good state)')
        self._finish()
        return False

    def _finish(self) -> None:
        self.done = True
        for v in self.vehicles:
            if v.watch is not None:
                v.watch.stop()      # no more commands are expected
        self._t_end_wall = wall_now()
        if self.diverged is None:
            self.get_logger().info(f'run complete: {self.k} steps, t = '
                                   f'{cv.ns_to_s(self.t_ns(self.k)):.3f} s; '
                                   f'{self.stats_summary()}')
        self.write_stats()
        if self.exit_at_end:
            # Exiting at once would drop samples still being (re)sent to slow reliable
            # readers; linger, then exit.
            self._exit_timer = self.create_timer(max(self.linger_s, 1e-3), self._exit,
                                                 clock=self._steady)

    def _exit(self) -> None:
        # A context shutdown ends spin() like SIGINT does (run_node returns 0); raising
        # SystemExit from a callback would be logged as a fatal callback exception.
        self.context.try_shutdown()

    def _gates_open(self) -> bool:
        if self.clock_authority.holding:    # a second clock at t_0, its name not known yet
            return False
        return all([v.gate.is_open() for v in self.vehicles])   # each logs its opening

    def _refuse_clock(self) -> None:
        """A second /clock at t_0 (ros/clock_authority.py has said whose): exit status 4."""
        self.exit_status = EXIT_CLOCK_CONFLICT
        self.done = True
        self.write_stats()
        self.context.try_shutdown()

    # -- lockstep -----------------------------------------------------------------------
    def _on_command(self, raw: bytes, v: _Vehicle) -> None:
        if self.done:
            return
        got = take(self, raw, self._decode, self._convert, v.cmd_name)
        if got is None:
            return
        t_ns, cmd = got
        k_msg, rem = divmod(t_ns, self.h_ns)
        if rem == 0 and self.latency.published_at(k_msg) is not None:
            if self.mode == 'lockstep' and k_msg != self.k:
                return  # an answer to an older, re-published step
            self.latency.answered(k_msg, wall_now())
        if self.mode != 'lockstep':
            v.cmd = cmd
            v.watch.seen(wall_now())
            return
        if k_msg != self.k or rem != 0:
            return
        if self.k == 0 and not self._gates_open():
            return  # the retry timer re-publishes t_0 until the graph is complete
        v.cmd = cmd
        if any(u.cmd is None for u in self.vehicles):
            return  # a fleet steps once every vehicle's command for t_k is in
        self._late_warned = False
        if self.k == 0:
            # The run's speed is measured from the graph's first answer: the wait for
            # t_0 is discovery and the start gate, not stepping.
            self._t_start_wall = wall_now()
        if self.N is not None and self.k >= self.N:
            self._finish()
            return
        stepped = self._step()
        for u in self.vehicles:
            u.cmd = None
        if stepped:
            self._publish_state()

    def _retry(self) -> None:
        if self.done:
            return
        published = self.latency.published_at(self.k)
        waited = 0.0 if published is None else wall_now() - published
        if waited >= self.retry_s:
            self._publish_state()   # the same stamp again (its first publish time is kept)
        if waited > self.warn_after_s and not self._late_warned:
            self._late_warned = True
            missing = ', '.join(v.cmd_name for v in self.vehicles if v.cmd is None)
            self.get_logger().warning(
                f'lockstep: no {missing} for t = {cv.ns_to_s(self.t_ns(self.k)):.3f} s after '
                f'{waited:.1f} s; holding (is the controller chain running?)')

    # -- free running -------------------------------------------------------------------
    def _free_tick(self) -> None:
        if self.done:
            return
        if self.N is not None and self.k >= self.N:
            self._finish()
            return
        if self.k == 0:
            if not self._gates_open() or any(v.cmd is None for v in self.vehicles):
                self._publish_state()   # t_0 again: wait for the graph and its first answer
                return
            self._t_start_wall = wall_now()     # the run's speed from the first step
        if self._step():
            self._publish_state()

    # -- statistics ---------------------------------------------------------------------
    def stats(self) -> dict:
        end = self._t_end_wall if self._t_end_wall is not None else wall_now()
        wall = (end - self._t_start_wall) if self._t_start_wall is not None else 0.0
        sim_t = cv.ns_to_s(self.t_ns(self.k))
        out = {'mode': self.mode, 'steps': self.k, 'h_s': self.scenario.sim.h,
               'sim_time_s': sim_t, 'wall_time_s': wall,
               'realtime_factor': sim_t / wall if wall > 0 else None}
        if self.vehicles[0].namespace:
            out['vehicles'] = [v.namespace for v in self.vehicles]
        if self.exit_status == EXIT_CLOCK_CONFLICT:
            out['refused'] = 'another /clock publisher on the domain'
        if self.diverged is not None:
            out['diverged'] = self.diverged
        out.update(self.latency.stats())
        return out

    def stats_summary(self) -> str:
        s = self.stats()
        rt = s['realtime_factor']
        txt = f'real-time factor {rt:.2f}' if rt else 'no timing'
        if 'latency_median_ms' in s:
            txt += (f', odom->{self._cmd.name} latency median {s["latency_median_ms"]:.3f} ms, '
                    f'p99 {s["latency_p99_ms"]:.3f} ms')
        return txt

    def write_stats(self) -> None:
        if self.stats_file:
            with open(self.stats_file, 'w') as fh:
                json.dump(self.stats(), fh, indent=2)

    def on_shutdown(self) -> None:
        if not self.done:
            self.write_stats()


def main(args=None):
    return run_node(SimulatorNode, args)


if __name__ == '__main__':
    sys.exit(main())
