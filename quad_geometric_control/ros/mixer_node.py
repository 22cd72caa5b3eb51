"""Rotor mixing node, eq. (44) with priority saturation (core/laws/mixer.py).

Subscribes ``wrench_cmd`` (WrenchStamped, base_link FLU); publishes ``rotor_cmd``
(sensor_msgs/JointState: rotor_1..rotor_4, velocity = ω̄_i rad/s, effort = rotor thrust
k_f ω̄_i² N) with the same stamp. Logs (throttled) when the command had to be saturated.
"""
from __future__ import annotations

from geometry_msgs.msg import WrenchStamped
from sensor_msgs.msg import JointState

from ..core.laws.mixer import FastMixer
from . import cdr
from . import conversions as cv
from . import qos
from .node_base import LogThrottle, QgcNode, run_node


class MixerNode(QgcNode):
    def __init__(self, **kwargs):
        super().__init__('mixer', None, reads_clock=False, **kwargs)
        self.mixer = FastMixer(self.scenario.vehicle.rotor)
        self.saturated_count = 0
        self._saturation_log = LogThrottle(2.0)
        self.pub = self.create_publisher(JointState, 'rotor_cmd', qos.STATE)
        self.create_subscription(WrenchStamped, 'wrench_cmd', self._on_wrench, qos.STATE,
                                 raw=True)   # CDR in and out: ros/cdr.py

    def _on_wrench(self, raw: bytes) -> None:
        got = self.take(raw, cdr.wrench_stamped, cv.wrench_from_msg, 'wrench_cmd')
        if got is None:
            return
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
    main()
