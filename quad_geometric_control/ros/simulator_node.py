"""LGVI simulator node: the plant, and the owner of time in simulation.

Publishes ``/clock``, ``odom`` and (``publish_tf``) ``/tf``; subscribes ``rotor_cmd``, or
``wrench_cmd`` with ideal actuators; one vehicle, or one per ``fleet.namespaces`` on one
clock. The README (Nodes; Topics and frames: "The simulator's run") says how it steps,
ends and refuses a second clock. The plant is core/plant's ``Plant`` and when to step is
core/sim_loop's ``SimLoop``: this module is their topics and timers.
"""
from __future__ import annotations

import json
import sys

from rclpy.clock import Clock, ClockType
from rosgraph_msgs.msg import Clock as ClockMsg

from ..core.sim_loop import DIVERGED, END, EXIT_CLOCK_CONFLICT, EXIT_DIVERGED, PUBLISH, SimLoop
from .clock_authority import ClockAuthority
from .odom_tf import OdomTf
from .params import QgcNode
from .runtime import run_node, wall_now
from .stamp_join import InputWatch, start_watchdog, take
from .start_gate import StartGate
from .wire import cdr
from .wire import conversions as cv
from .wire import topics as T

__all__ = ['SimulatorNode', 'EXIT_DIVERGED', 'EXIT_CLOCK_CONFLICT', 'main']


class SimulatorNode(QgcNode):
    def __init__(self, **kwargs):
        super().__init__('simulator', wall_clock=True, **kwargs)
        sc, sm = self.scenario, self.scenario.flat['simulator']
        shared, self._sm = sc.flat['shared'], sm
        # the scenario's plant(s), the same the offline loop steps: ideal actuators take
        # the wrench, rotors the speeds
        self._cmd, self._convert = ((T.WRENCH_CMD, cv.wrench_from_msg)
                                    if sc.vehicle.actuators == 'ideal'
                                    else (T.ROTOR_CMD, cv.rotor_speeds_from_msg))
        self.run = SimLoop.from_scenario(sc, self._cmd.name, now=wall_now)
        self.plant = self.run.plants[0]   #: the single vehicle's plant (a fleet: the first's)
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.pub_clock = T.publisher(self, T.CLOCK)
        self._world_frame = shared['world_frame']
        self._tf = OdomTf(self, shared['publish_tf'])
        # per vehicle: odom, start gate, command (free running: its watch); one vehicle on
        # the node's relative topics, or each fleet vehicle in its namespace (absolute)
        self._odom, self._gates, self._watches = [], [], []
        for i, ns in enumerate(self.run.names):
            pub = T.publisher(self, T.ODOM, name=f'{ns}/{T.ODOM.name}' if ns else None)
            self._odom.append(pub)
            self._gates.append(StartGate(self, pub, sm['start_gate'], sm['start_settle_s'],
                                         namespace=ns or None))
            T.subscription(self, self._cmd, lambda raw, i=i: self._on_command(raw, i),
                           name=self.run.cmd_names[i] if ns else None, raw=True)  # CDR in, out
            if not self.run.lockstep:
                self._watches.append(InputWatch(self, self.run.cmd_names[i], shared[
                    'input_timeout_s'], 'holding the last command'))
        if self.run.lockstep:
            self.create_timer(sm['retry_s'], self._retry, clock=self._steady)
            self._publish_state()
        else:
            self.create_timer(sm['step_period_s'] or sc.sim.h, self._free_tick, clock=self._steady)
            start_watchdog(self, self._watches)
        self.clock_authority = ClockAuthority(self, self._steady, lambda: self.run.k > 0,
                                              lambda: self.run.done, self._refuse_clock)
        self.get_logger().info(f'simulator ready: {self.run.describe()}')

    @property
    def exit_status(self) -> int:
        """The process's (run_node returns it): 0, EXIT_DIVERGED or EXIT_CLOCK_CONFLICT."""
        return self.run.exit_status

    def _publish_state(self) -> None:
        t_ns = self.run.t_ns()
        self.pub_clock.publish(ClockMsg(clock=cv.time_msg(t_ns)))
        for pub, plant, ns in zip(self._odom, self.run.plants, self.run.names):
            odom = cdr.odom(plant.odometry, t_ns, self._world_frame)
            pub.publish(odom)
            if self._tf.active:     # from the view odom was packed from; a fleet: uav1/base_link
                self._tf.publish(cdr.odometry(odom), ns)
        self.run.published()

    def _act(self, what: str | None) -> None:
        if what == PUBLISH:
            self._publish_state()
        elif what in (END, DIVERGED):
            self._finish()

    def _finish(self) -> None:
        self.run.end()
        for w in self._watches:
            w.stop()                # no more commands are expected
        if self.run.diverged is None:
            self.get_logger().info(self.run.end_line())
        else:
            self.get_logger().error(self.run.end_line())
        self.write_stats()
        if self._sm['exit_at_end']:
            # Exiting at once would drop samples still being (re)sent to slow reliable
            # readers: linger, then shut the context down (spin() ends as on SIGINT).
            self._exit_timer = self.create_timer(max(self._sm['linger_s'], 1e-3),
                                                 self.context.try_shutdown, clock=self._steady)

    def _gates_open(self) -> bool:
        if self.clock_authority.holding:    # a second clock at t_0, its name not known yet
            return False
        return all([g.is_open() for g in self._gates])   # each logs its opening

    def _refuse_clock(self) -> None:
        """A second /clock at t_0 (ros/clock_authority.py has said whose): exit status 4."""
        self.run.refuse('another /clock publisher on the domain')
        self.write_stats()
        self.context.try_shutdown()

    def _on_command(self, raw: bytes, i: int) -> None:
        if self.run.done:
            return
        got = take(self, raw, self._cmd.decode, self._convert, self.run.cmd_names[i])
        if got is not None:
            self._act(self.run.command(i, *got, self._gates_open))
            if self._watches:
                self._watches[i].seen(wall_now())

    def _retry(self) -> None:
        if self.run.done:
            return
        republish, late = self.run.overdue()
        if republish:
            self._publish_state()   # the same stamp again (its first publish time is kept)
        if late is not None:
            self.get_logger().warning(late)

    def _free_tick(self) -> None:
        if not self.run.done:
            self._act(self.run.tick(self._gates_open))

    def write_stats(self) -> None:
        if self._sm['stats_file']:
            with open(self._sm['stats_file'], 'w') as fh:
                json.dump(self.run.stats(), fh, indent=2)

    def on_shutdown(self) -> None:
        if not self.run.done:
            self.write_stats()


def main(args=None):
    return run_node(SimulatorNode, args)


if __name__ == '__main__':
    sys.exit(main())
