"""Finite-time attitude control node, eq. (27)–(34), and the thrust of eq. (18).

Subscribes ``odom`` and ``attitude_target``; for matching stamps publishes ``wrench_cmd``
(geometry_msgs/WrenchStamped in base_link, FLU): force.z = f = e3ᵀRᵀφ̄_c (clamped),
torque = τ of eq. (32).
"""
from __future__ import annotations

from geometry_msgs.msg import WrenchStamped
from trajectory_msgs.msg import MultiDOFJointTrajectory

from ..core.laws.attitude import FastFiniteTimeAttitudeController
from ..core.laws.position import thrust_magnitude
from . import cdr
from . import conversions as cv
from .node_base import StampedStage, run_node


class AttitudeControlNode(StampedStage):
    def __init__(self, **kwargs):
        super().__init__('attitude_control', 'attitude_control', reads_clock=False, **kwargs)
        self._make_stage()
        self.setup_inputs(MultiDOFJointTrajectory, 'attitude_target',
                          lambda m: cv.target_from_attitude_msg(m, self.scenario.vehicle.mass),
                          WrenchStamped, 'wrench_cmd')

    def _make_stage(self):
        sc = self.scenario
        self.stage = FastFiniteTimeAttitudeController(sc.vehicle.J, sc.attitude)
        self.f_min, self.f_max = sc.position.f_min, sc.position.f_max

    def on_scenario_changed(self) -> None:
        self._make_stage()

    def compute(self, state, target, t_ns: int):
        """f of eq. (18) from φ̄_c and this R, τ of eq. (32)."""
        f = thrust_magnitude(target.phi_c, state.R, self.f_min, self.f_max)
        tau = self.stage.update(state, target)
        return cdr.wrench(f, tau, t_ns)


def main(args=None):
    return run_node(AttitudeControlNode, args)


if __name__ == '__main__':
    main()
