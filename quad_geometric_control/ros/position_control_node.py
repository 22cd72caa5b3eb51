"""Position / thrust-direction control node, eq. (17)–(21) and Ω_d, Ω̇_d.

Subscribes ``odom`` and ``reference`` (both in ``world_frame``, map or odom); when both
are present for the same stamp it runs ``core.laws.position.FastPositionController.update``
(eq. 17–21 on floats) and publishes ``attitude_target`` (MultiDOFJointTrajectory in
``world_frame``: R_d, Ω_d, Ω̇_d, φ̄_c/m). Nothing is published without fresh odometry.
When the reference falls ``input_timeout_s`` behind the odometry (guidance stalled or gone
while the plant's time runs on) the last reference is held as a hover point
(``core/failsafe.hold_reference``) and the log says so. Its gains apply at run time.
"""
from __future__ import annotations

import sys

from ..core.failsafe import hold_reference
from ..core.laws.position import FastPositionController
from .params import group_names
from .runtime import run_node
from .stamp_join import StampedStage
from .wire import cdr
from .wire import conversions as cv
from .wire import topics as T


class PositionControlNode(StampedStage):
    LIVE = group_names('position_control')

    def __init__(self, **kwargs):
        super().__init__('position_control', wall_clock=True, **kwargs)
        self._make_stage()
        wf = self.world_frame
        self.setup_inputs(T.REFERENCE, lambda m: cv.flat_from_reference(m, wf), T.ATTITUDE_TARGET,
                          'holding the last reference as a hover point')

    def _make_stage(self):
        sc = self.scenario
        self.stage = FastPositionController(sc.vehicle.mass, sc.vehicle.g, sc.position, sc.sim.h)

    def on_scenario_changed(self) -> None:
        self._make_stage()

    def compute(self, state, ref, t_ns: int):
        """R_d, Ω_d, Ω̇_d, φ̄_c of eq. (17)–(21) for this stamp."""
        target = self.stage.update(state, ref)
        return cdr.attitude_target(target, ref.b, self.scenario.vehicle.mass, t_ns,
                                   self.world_frame)

    def hold(self, state, last_ref, t_ns: int):
        """The last reference as a hover point (guidance is behind or gone)."""
        return self.compute(state, hold_reference(last_ref, cv.ns_to_s(t_ns)), t_ns)


def main(args=None):
    return run_node(PositionControlNode, args)


if __name__ == '__main__':
    sys.exit(main())
