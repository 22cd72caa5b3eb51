"""LGVI simulator node: the plant, and the owner of time in simulation.

Publishes ``/clock`` (rosgraph_msgs/Clock) and ``odom`` (nav_msgs/Odometry, ENU/FLU).
The plant is core/plant's ``Plant``, the code the offline loop steps: with
``vehicle.actuators: rotors`` the node subscribes ``rotor_cmd`` (sensor_msgs/JointState)
and the rotor speeds go through the rotor model (limits, motor lag, u = K⟨ω̄²⟩, eq. 44);
with ``ideal`` it subscribes ``wrench_cmd`` (geometry_msgs/WrenchStamped) and applies
(f, τ) exactly (eqs. 41–43). The LGVI (eq. 45) then advances the state.

Modes (parameter ``mode``):

* ``lockstep`` (default): publish /clock and odom stamped t_k, wait for the command
  (rotor_cmd; wrench_cmd with ideal actuators) stamped t_k, integrate to t_k+1, repeat.
  The run is deterministic and as fast as the graph allows, and equals
  ``core.closed_loop`` to round-off. While waiting, odom t_k is
  re-published every ``retry_s`` (a subscriber may not have matched yet at start-up; the
  stages answer a repeated stamp from their cache), and a warning is logged once the
  command is ``warn_after_s`` late — the simulator holds, it does not crash.
* ``free_running``: step on the wall clock every h, applying the newest command
  (zero-order hold). Measures the odom → command latency of the chain.

With ``duration`` > 0 the run ends after the command for t_N (N = duration/h) arrives (or
at t_N in free-running mode); with ``exit_at_end`` the node then exits, so a bring-up can
stop the graph. ``stats_file`` receives a JSON summary on exit.
"""
from __future__ import annotations

import json
from collections import deque

import numpy as np
from geometry_msgs.msg import WrenchStamped
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState

from ..core.closed_loop import initial_state
from ..core.plant.vehicle import Plant
from . import cdr
from . import conversions as cv
from . import qos
from .node_base import QgcNode, run_node


LATENCY_WINDOW_STEPS = 200  # odom publish times kept for matching rotor_cmd answers


LATENCY_SAMPLES = 100_000  # statistics window (newest samples)


class SimulatorNode(QgcNode):
    def __init__(self, **kwargs):
        super().__init__('simulator', 'simulator', reads_clock=False, **kwargs)
        sc = self.scenario
        sm = sc.flat['simulator']
        self.mode = sm['mode']
        self.h_ns = int(round(sc.sim.h * 1e9))
        self.N = sc.sim.steps if sc.sim.T > 0 else None
        # the scenario's simulated vehicle (core/plant: actuators, disturbances, model
        # error, odometry model), the same Plant the offline loop steps
        self.plant = Plant.from_scenario(sc, initial_state(sc))
        self.ideal = self.plant.rotors is None
        self.k = 0
        self.done = False
        self.retry_s = sm['retry_s']
        self.warn_after_s = sm['warn_after_s']
        self.exit_at_end = sm['exit_at_end']
        self.linger_s = sm['linger_s']
        self._gate = self._parse_gate(sm['start_gate'])
        self._settle_s = sm['start_settle_s']
        self._gate_open_wall = None if (self._gate or self._settle_s > 0) else 0.0
        self.stats_file = sm['stats_file']
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._published_wall = {}   # k -> wall time odom k was first published
        # the newest latency samples only: an endless run must not grow without bound
        self.latencies_s = deque(maxlen=LATENCY_SAMPLES)
        self._last_cmd = None       # free-running: newest command
        self._late_warned = False
        self._t_start_wall = None
        self._t_end_wall = None

        self.pub_clock = self.create_publisher(ClockMsg, '/clock', qos.CLOCK)
        self.pub_odom = self.create_publisher(Odometry, 'odom', qos.STATE)
        # CDR in and out: ros/cdr.py. Ideal actuators take the wrench, rotors the speeds.
        if self.ideal:
            self._cmd_topic, self._decode = 'wrench_cmd', (cdr.wrench_stamped,
                                                           cv.wrench_from_msg)
            self.create_subscription(WrenchStamped, 'wrench_cmd', self._on_command,
                                     qos.STATE, raw=True)
        else:
            self._cmd_topic, self._decode = 'rotor_cmd', (cdr.joint_state,
                                                          cv.rotor_speeds_from_msg)
            self.create_subscription(JointState, 'rotor_cmd', self._on_command, qos.STATE,
                                     raw=True)
        if self.mode == 'lockstep':
            self.create_timer(self.retry_s, self._retry, clock=self._steady)
            self._publish_state()
        else:
            self.create_timer(sc.sim.h, self._free_tick, clock=self._steady)
        self.get_logger().info(
            f'simulator ready: {self.mode}, h = {sc.sim.h} s, '
            f'{"endless" if self.N is None else f"{self.N} steps"}, LGVI {sc.sim.integrator}, '
            f'{sc.vehicle.actuators} actuators (input {self._cmd_topic})')

    # -- time and publishing ------------------------------------------------------------
    def t_ns(self, k: int) -> int:
        return k * self.h_ns

    def _wall(self) -> float:
        return self._steady.now().nanoseconds * 1e-9

    def _publish_state(self) -> None:
        t_ns = self.t_ns(self.k)
        clock = ClockMsg()
        clock.clock = cv.time_msg(t_ns)
        self.pub_clock.publish(clock)
        self.pub_odom.publish(cdr.odom(self.plant.odometry, t_ns))
        now = self._wall()
        self._published_wall.setdefault(self.k, now)
        if self._t_start_wall is None:
            self._t_start_wall = now

    def _step(self, cmd) -> None:
        if self.ideal:
            f, tau = cmd
            self.plant.step(f, tau)
        else:
            self.plant.step(None, None, np.square(cmd))
        self.k += 1
        # Keep a window of publish times: in free-running mode an answer more than two
        # steps late must still count in the latency statistics, not vanish from them.
        self._published_wall.pop(self.k - LATENCY_WINDOW_STEPS, None)

    def _finish(self) -> None:
        self.done = True
        self._t_end_wall = self._wall()
        self.get_logger().info(f'run complete: {self.k} steps, t = '
                               f'{cv.ns_to_s(self.t_ns(self.k)):.3f} s; {self.stats_summary()}')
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

    # -- start gate ---------------------------------------------------------------------
    @staticmethod
    def _parse_gate(spec: str) -> dict:
        gate = {}
        for item in filter(None, (x.strip() for x in spec.split(','))):
            topic, _, count = item.partition(':')
            if not count.isdigit():
                raise ValueError(f'start_gate: expected topic:count, got {item!r}')
            gate[topic] = int(count)
        return gate

    def _started(self) -> bool:
        """True once every gated topic has its subscribers (and the settle time passed).

        A recorder that discovers a publisher late would otherwise miss the first steps:
        discovery between two processes took up to ~3 s on a loaded 2-core machine.
        """
        now = self._wall()
        if self._gate_open_wall is None:
            ns = self.get_namespace().rstrip('/')
            for topic, count in self._gate.items():
                name = topic if topic.startswith('/') else f'{ns}/{topic}'
                # odom is ours: count the readers our writer has matched (the graph's
                # count can come first, and a reader not yet matched misses steps)
                n = (self.pub_odom.get_subscription_count() if topic == 'odom'
                     else self.count_subscribers(name))
                if n < count:
                    return False
            self._gate_open_wall = now
            self.get_logger().info(f'start gate open: {self._gate}')
        return now - self._gate_open_wall >= self._settle_s

    # -- lockstep -----------------------------------------------------------------------
    def _on_command(self, raw: bytes) -> None:
        if self.done:
            return
        got = self.take(raw, *self._decode, self._cmd_topic)
        if got is None:
            return
        t_ns, cmd = got
        k_msg, rem = divmod(t_ns, self.h_ns)
        if rem == 0 and k_msg in self._published_wall:
            if self.mode == 'lockstep' and k_msg != self.k:
                return  # an answer to an older, re-published step
            if self.mode != 'lockstep' or k_msg > 0:  # t_0 waits for discovery, not the chain
                self.latencies_s.append(self._wall() - self._published_wall[k_msg])
        if self.mode != 'lockstep':
            self._last_cmd = cmd
            return
        if k_msg != self.k or rem != 0:
            return
        if self.k == 0 and not self._started():
            return  # the retry timer re-publishes t_0 until the graph is complete
        self._late_warned = False
        if self.k == 0:
            # The run's speed is measured from the graph's first answer: the wait for
            # t_0 is discovery and the start gate, not stepping.
            self._t_start_wall = self._wall()
        if self.N is not None and self.k >= self.N:
            self._finish()
            return
        self._step(cmd)
        self._publish_state()

    def _retry(self) -> None:
        if self.done:
            return
        waited = self._wall() - self._published_wall.get(self.k, self._wall())
        if waited >= self.retry_s:
            self.pub_odom.publish(cdr.odom(self.plant.odometry, self.t_ns(self.k)))
            clock = ClockMsg()
            clock.clock = cv.time_msg(self.t_ns(self.k))
            self.pub_clock.publish(clock)
        if waited > self.warn_after_s and not self._late_warned:
            self._late_warned = True
            self.get_logger().warning(
                f'lockstep: no {self._cmd_topic} for t = '
                f'{cv.ns_to_s(self.t_ns(self.k)):.3f} s after '
                f'{waited:.1f} s; holding (is the controller chain running?)')

    # -- free running -------------------------------------------------------------------
    def _free_tick(self) -> None:
        if self.done:
            return
        if self.N is not None and self.k >= self.N:
            self._finish()
            return
        cmd = self._last_cmd
        if cmd is None:  # nothing yet: zero wrench, or the rotors at idle
            cmd = ((0.0, np.zeros(3)) if self.ideal
                   else np.full(4, self.scenario.vehicle.rotor.omega_min))
        if self._t_start_wall is not None:  # the first tick publishes t_0 only
            self._step(cmd)
        self._publish_state()

    # -- statistics ---------------------------------------------------------------------
    def stats(self) -> dict:
        end = self._t_end_wall if self._t_end_wall is not None else self._wall()
        wall = (end - self._t_start_wall) if self._t_start_wall is not None else 0.0
        sim_t = cv.ns_to_s(self.t_ns(self.k))
        lat = np.array(self.latencies_s) * 1e3
        out = {'mode': self.mode, 'steps': self.k, 'h_s': self.scenario.sim.h,
               'sim_time_s': sim_t, 'wall_time_s': wall,
               'realtime_factor': sim_t / wall if wall > 0 else None,
               'latency_samples': int(lat.size)}
        if lat.size:
            out.update(latency_median_ms=float(np.median(lat)),
                       latency_p99_ms=float(np.percentile(lat, 99)),
                       latency_max_ms=float(lat.max()))
        return out

    def stats_summary(self) -> str:
        s = self.stats()
        rt = s['realtime_factor']
        txt = f'real-time factor {rt:.2f}' if rt else 'no timing'
        if 'latency_median_ms' in s:
            txt += (f', odom->rotor_cmd latency median {s["latency_median_ms"]:.3f} ms, '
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
    main()
