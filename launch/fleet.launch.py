"""ros2 launch quad_geometric_control fleet.launch.py [vehicles:=2] [spacing:=2.0]
[scenario:=FILE] [mode:=lockstep|free_running] [record:=true|false] [storage:=mcap|sqlite3]
[bag_dir:=DIR] [compose:=true|false]

Several simulated vehicles on one clock, the graph ``qgc-bringup --vehicles N`` starts
(tools/bringup.py ``fleet_graph``, the one source of both):

* in each namespace ``/uav1`` … ``/uavN``: guidance, position_control, attitude_control
  and mixer (compose:=true: one control_chain process), vehicle k's plan moved
  (k − 1)·spacing east (``trajectory.offset_ned``), and with record:=true a recorder into
  ``bag_dir/uavK``;
* one simulator for the fleet (``fleet.namespaces``): one plant per namespace, started
  (k − 1)·spacing east of the scenario's start, and the one ``/clock`` of the domain; its
  start gate holds t_0 until every namespace's stages and recorder subscribe;
* the simulator's exit ends the launch.
"""
import os
import time

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, OpaqueFunction, RegisterEventHandler
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from quad_geometric_control.tools.bringup import fleet_graph

PACKAGE = 'quad_geometric_control'
ARGUMENTS = {   # name: (default, description, choices)
    'vehicles': ('2', 'number of vehicles (at least 2; one vehicle: helix.launch.py)', None),
    'spacing': ('2.0', 'distance between neighbouring vehicles and their plans, east [m]',
                None),
    'scenario': (os.path.join(get_package_share_directory(PACKAGE), 'config',
                              'paper_helix.yaml'), 'scenario (ROS 2 parameter file)', None),
    'mode': ('lockstep', 'simulator mode', ['lockstep', 'free_running']),
    'record': ('true', 'record a bag per vehicle', ['true', 'false']),
    'storage': ('mcap', 'bag storage', ['mcap', 'sqlite3']),
    # evaluated when the launch file is loaded: one new directory per launch
    'bag_dir': (f'qgc_fleet_{time.strftime("%Y%m%d_%H%M%S")}_{os.getpid()}',
                'directory of the bags, one per vehicle (must not exist)', None),
    'compose': ('false', "each vehicle's chain in one process (control_chain)",
                ['true', 'false']),
}


def _fleet(context):
    """The nodes of fleet_graph, and the shutdown when the simulator exits."""
    arg = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
    scenario = arg['scenario']
    actions = []
    for executable, namespace, params in fleet_graph(
            scenario, int(arg['vehicles']), float(arg['spacing']), arg['bag_dir'],
            record=arg['record'] == 'true', compose=arg['compose'] == 'true',
            storage=arg['storage']):
        if executable == 'simulator':
            params = dict(params, mode=arg['mode'])
        # control_chain gets no name=: it would rename all the nodes of the process to one
        named = {} if executable == 'control_chain' else {'name': executable}
        node = Node(package=PACKAGE, executable=executable, **named, namespace=namespace,
                    parameters=[scenario, params], output='screen')
        actions.append(node)
        if executable == 'simulator':
            actions.append(RegisterEventHandler(OnProcessExit(
                target_action=node,
                on_exit=[EmitEvent(event=Shutdown(reason='simulator finished the run'))])))
    return actions


def generate_launch_description():
    actions = [DeclareLaunchArgument(name, default_value=default, description=text,
                                     **({'choices': choices} if choices else {}))
               for name, (default, text, choices) in ARGUMENTS.items()]
    actions.append(OpaqueFunction(function=_fleet))
    return LaunchDescription(actions)
