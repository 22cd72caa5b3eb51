"""Composed mode: the control chain's nodes in one process, on one executor.

ROS 2's composition pattern for Python (rclcpp's component container has no rclpy
counterpart): guidance, position_control, attitude_control and mixer are the same node
classes as in their own processes, with the same names, parameters and topics, added to
one executor (``ros/runtime.py``), and what one publishes reaches the others by a
function call (``ros/local_bus.py``; everything still goes out on DDS for the rest of the
graph). So a user chooses separate processes (a stage that dies takes nothing else with
it; ``qgc-bringup --respawn`` restarts it) or one process (a step crosses two process
boundaries instead of five: docs/performance.md has the latency).

    python -m quad_geometric_control.ros.control_chain [--nodes guidance,position_control] \\
        --ros-args --params-file config/paper_helix.yaml

With a MAVLink plant (``qgc-bringup --plant mavlink --compose``) the process holds
guidance, position_control and ``mavlink_bridge``: telemetry → odom → reference →
attitude_target → setpoint in one call stack, no process boundary. The bridge needs
rclpy's SingleThreadedExecutor (its socket wakes the executor through a guard condition,
which the EventsExecutor does not support), so that process spins on it; the bridge's
exit status is the process's.

``qgc-bringup --compose`` and ``launch/helix.launch.py compose:=true`` start it; the ROS
executable is ``control_chain``. Every node reads its own block of the parameter file
(``/**/guidance``...), a namespace remap (``-r __ns:=/uav1``) moves all of them, and
``-r __node:=`` must not be used (it would give all four one name).
"""
from __future__ import annotations

import argparse
import functools
import sys

from rclpy.utilities import remove_ros_args

from .attitude_control_node import AttitudeControlNode
from .guidance_node import GuidanceNode
from .local_bus import LocalBus
from .mavlink_bridge_node import MavlinkBridgeNode
from .mixer_node import MixerNode
from .position_control_node import PositionControlNode
from .runtime import run_nodes

#: the chain's nodes in the order a step flows through them
CHAIN_NODES = {'guidance': GuidanceNode, 'position_control': PositionControlNode,
               'attitude_control': AttitudeControlNode, 'mixer': MixerNode}
#: what else a composed process can hold: the MAVLink plant's end of the chain
PLANT_NODES = {'mavlink_bridge': MavlinkBridgeNode}


def main(args=None) -> int:
    argv = remove_ros_args(sys.argv if args is None else args)[1:]
    ap = argparse.ArgumentParser(prog='control_chain', description=__doc__.splitlines()[0])
    known = {**CHAIN_NODES, **PLANT_NODES}
    ap.add_argument('--nodes', default=','.join(CHAIN_NODES),
                    help=f'comma-separated subset of {",".join(known)} (default: the four '
                         'chain stages)')
    names = [n for n in ap.parse_args(argv).nodes.split(',') if n]
    unknown = sorted(set(names) - set(known))
    if unknown or not names:
        ap.error(f'--nodes: unknown {unknown}' if unknown else '--nodes: empty')
    bus = LocalBus()
    kind = 'single' if 'mavlink_bridge' in names else None
    return run_nodes([functools.partial(known[n], bus=bus) for n in names], args,
                     executor_kind=kind)


if __name__ == '__main__':
    sys.exit(main())
