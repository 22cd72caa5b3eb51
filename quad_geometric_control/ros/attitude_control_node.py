"""Finite-time attitude control node, eq. (27)–(34), and the thrust of eq. (18).

Subscribes ``odom`` and ``attitude_target`` (both in ``world_frame``); for matching stamps
publishes ``wrench_cmd`` (geometry_msgs/WrenchStamped in base_link, FLU):
force.z = f = e3ᵀRᵀφ̄_c (clamped), torque = τ of eq. (32). When the attitude target falls
2 × ``input_timeout_s`` behind the odometry (position control gone while the plant's time
runs on; twice position control's wait, so that a position hold comes first and is
flown) it holds level attitude at hover thrust (``core/failsafe.level_target``) and the
log says so. Its gains apply at run time.
"""
from __future__ import annotations

import sys

from ..core.failsafe import level_target
from ..core.laws.attitude import FastFiniteTimeAttitudeController
from ..core.laws.position import thrust_magnitude
from .params import group_names
from .runtime import run_node
from .stamp_join import StampedStage
from .wire import cdr
from .wire import conversions as cv
from .wire import topics as T


class AttitudeControlNode(StampedStage):
    LIVE = group_names('attitude_control')
    HOLD_AFTER = 2      # position control's hold (after 1 x input_timeout_s) comes first

    def __init__(self, **kwargs):
        super().__init__('attitude_control', wall_clock=True, **kwargs)
        self._make_stage()
        wf = self.world_frame
        self.setup_inputs(T.ATTITUDE_TARGET,
                          lambda m: cv.target_from_attitude_msg(
                              m, self.scenario.vehicle.mass, wf),
                          T.WRENCH_CMD, 'holding level attitude at hover thrust')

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

    def hold(self, state, last_target, t_ns: int):
        """Level attitude at the current heading, hover thrust (position control gone)."""
        veh = self.scenario.vehicle
        return self.compute(state, level_target(state.R, veh.mass, veh.g, cv.ns_to_s(t_ns)),
                            t_ns)


def main(args=None):
    return run_node(AttitudeControlNode, args)


if __name__ == '__main__':
    sys.exit(main())
