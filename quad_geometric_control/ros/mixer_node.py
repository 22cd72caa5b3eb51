"""Rotor mixing node, eq. (44) with priority saturation (core/laws/mixer.py).

Subscribes ``wrench_cmd`` (WrenchStamped, base_link FLU); publishes ``rotor_cmd``
(sensor_msgs/JointState: rotor_1..rotor_4, velocity = ω̄_i rad/s, effort = rotor thrust
k_f ω̄_i² N) with the same stamp. Logs (throttled) when the command had to be saturated,
and when ``wrench_cmd`` stops for ``input_timeout_s``: the mixer has no state of its own
to hold (no attitude), so it can only say so — in lockstep the simulator then waits, in
free-running mode it holds the last rotor command (and logs that too), a PX4 would fail
safe.
"""
from __future__ import annotations

import sys

from ..core.laws.mixer import FastMixer
from .params import QgcNode
from .runtime import LogThrottle, run_node, wall_now
from .stamp_join import InputWatch, start_watchdog, take
from .wire import cdr
from .wire import conversions as cv
from .wire import topics as T


class MixerNode(QgcNode):
    def __init__(self, **kwargs):
        super().__init__('mixer', wall_clock=True, **kwargs)
        self.mixer = FastMixer(self.scenario.vehicle.rotor)
        self.saturated_count = 0
        self._saturation_log = LogThrottle(2.0)
        self.pub = T.publisher(self, T.ROTOR_CMD)
        self._decode = T.WRENCH_CMD.decode
        T.subscription(self, T.WRENCH_CMD, self._on_wrench, raw=True)  # CDR in and out
        self.watch = InputWatch(self, T.WRENCH_CMD.name,
                                self.scenario.flat['shared']['input_timeout_s'],
                                'no rotor command to give until it returns')
        start_watchdog(self, (self.watch,))

    def _on_wrench(self, raw: bytes) -> None:
        got = take(self, raw, self._decode, cv.wrench_from_msg, T.WRENCH_CMD.name)
        if got is None:
            return
        self.watch.seen(wall_now())
        t_ns, (f, tau) = got
        res = self.mixer.mix(f, tau)
        if res.saturated:
            self.saturated_count += 1
            if self._saturation_log.ready():
                self.get_logger().warning(
                    f'rotor saturation: asked f={f:.2f} N tau={tau.round(3).tolist()} N m, '
                    f'gave f={res.f:.2f} N tau={res.tau.round(3).tolist()} N m '
                    f'({self.saturated_count} saturated commands so far)')
        thrust = self.mixer.rotor.k_f * res.omega_sq
        self.pub.publish(cdr.rotors(res.omega, t_ns, thrust))


def main(args=None):
    return run_node(MixerNode, args)


if __name__ == '__main__':
    sys.exit(main())
