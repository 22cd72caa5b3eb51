"""ros2 launch quad_geometric_control helix.launch.py [scenario:=FILE] [plant:=sim|mavlink]
[mode:=lockstep|free_running] [namespace:=/uav1] [record:=true|false]
[storage:=mcap|sqlite3] [bag_dir:=DIR] [test_vehicle:=true|false] [compose:=true|false]

The graph qgc-bringup starts (tools/bringup.py), each node its own process with the
scenario as its parameter file:

* plant:=sim (default): guidance, position_control, attitude_control, mixer and the LGVI
  simulator; the simulator's start gate (bringup.start_gate) holds t_0 until every stage
  and the recorder subscribe, so the bag has every step;
* plant:=mavlink: guidance, position_control and mavlink_bridge on the wall clock (PX4
  runs attitude control and mixing); a PX4 SITL on UDP 14540, or with test_vehicle:=true
  the project's PX4-like test vehicle (qgc-vehicle);
* compose:=true: the chain's nodes (guidance to mixer; guidance and position_control with
  plant:=mavlink) in one process on one executor (the control_chain executable,
  ros/control_chain.py), like qgc-bringup --compose;
* record:=true (default): the recorder, into bag_dir (default ``qgc_bag_<time>_<pid>``,
  a new directory per launch: the recorder refuses an existing one);
* the end of the run (the simulator, or the bridge, exiting) shuts the whole launch down.
"""
import os
import time

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import (DeclareLaunchArgument, EmitEvent, ExecuteProcess, OpaqueFunction,
                            RegisterEventHandler)
from launch.conditions import IfCondition
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import (AndSubstitution, EqualsSubstitution, LaunchConfiguration,
                                  NotSubstitution)
from launch_ros.actions import Node

from quad_geometric_control.tools.bringup import start_gate, vehicle_command

PACKAGE = 'quad_geometric_control'
ARGUMENTS = {   # name: (default, description, choices)
    'scenario': (os.path.join(get_package_share_directory(PACKAGE), 'config',
                              'paper_helix.yaml'), 'scenario (ROS 2 parameter file)', None),
    'plant': ('sim', 'the LGVI simulator or a PX4 vehicle over MAVLink', ['sim', 'mavlink']),
    'mode': ('lockstep', "simulator mode (plant:=sim)", ['lockstep', 'free_running']),
    'namespace': ('', 'namespace of every node, e.g. /uav1', None),
    'record': ('true', 'record a bag', ['true', 'false']),
    'storage': ('mcap', 'bag storage', ['mcap', 'sqlite3']),
    # evaluated when the launch file is loaded: one new directory per launch
    'bag_dir': (f'qgc_bag_{time.strftime("%Y%m%d_%H%M%S")}_{os.getpid()}',
                'bag directory (must not exist)', None),
    'test_vehicle': ('false', 'plant:=mavlink: start the PX4-like test vehicle instead of '
                     'flying a PX4 SITL', ['true', 'false']),
    'compose': ('false', "the chain's nodes in one process (control_chain)", ['true', 'false']),
}


def _node(executable, condition, *extra_params, arguments=()):
    # control_chain gets no name=: it would rename all the nodes of the process to one
    named = {} if executable == 'control_chain' else {'name': executable}
    return Node(package=PACKAGE, executable=executable, **named,
                namespace=LaunchConfiguration('namespace'),
                parameters=[LaunchConfiguration('scenario'), *extra_params],
                arguments=list(arguments), output='screen', condition=condition)


def _test_vehicle(context):
    """plant:=mavlink test_vehicle:=true: qgc-vehicle with the scenario's mass and the
    bridge's thrust model, as qgc-bringup starts it."""
    from quad_geometric_control.core.params import load_scenario
    path = LaunchConfiguration('scenario').perform(context)
    return [ExecuteProcess(cmd=vehicle_command(14540, load_scenario(path)),
                           name='vehicle', output='screen')]


def _simulator(context):
    """plant:=sim: the simulator, its start gate for the scenario's actuators (its input is
    rotor_cmd, or wrench_cmd with ideal actuators), whether the recorder runs and whether
    the chain is composed (bringup.start_gate); its exit ends the launch."""
    from quad_geometric_control.core.params import load_scenario
    ideal = load_scenario(LaunchConfiguration('scenario').perform(context)).vehicle.actuators
    gate = start_gate(record=LaunchConfiguration('record').perform(context) == 'true',
                      compose=LaunchConfiguration('compose').perform(context) == 'true',
                      ideal=ideal == 'ideal')
    simulator = _node('simulator', None,   # the OpaqueFunction's condition: plant:=sim
                      {'mode': LaunchConfiguration('mode').perform(context),
                       'start_gate': gate['start_gate'],
                       'start_settle_s': gate['start_settle_s']})
    return [simulator, _shutdown_on_exit('simulator', simulator)]


def _shutdown_on_exit(who, action):
    return RegisterEventHandler(OnProcessExit(
        target_action=action, on_exit=[EmitEvent(event=Shutdown(reason=f'{who} finished the '
                                                             'run'))]))


def generate_launch_description():
    arg = {name: LaunchConfiguration(name) for name in ARGUMENTS}
    is_sim = EqualsSubstitution(arg['plant'], 'sim')
    is_mavlink = EqualsSubstitution(arg['plant'], 'mavlink')
    composed = EqualsSubstitution(arg['compose'], 'true')
    sim, mavlink = IfCondition(is_sim), IfCondition(is_mavlink)
    sim_separate = IfCondition(AndSubstitution(is_sim, NotSubstitution(composed)))
    sim_composed = IfCondition(AndSubstitution(is_sim, composed))
    mavlink_separate = IfCondition(AndSubstitution(is_mavlink, NotSubstitution(composed)))
    mavlink_composed = IfCondition(AndSubstitution(is_mavlink, composed))
    recording = EqualsSubstitution(arg['record'], 'true')
    wall_clock = {'use_sim_time': False}           # PX4 runs in real time: no /clock
    # guidance takes off from where the vehicle is and joins the plan (as qgc-bringup)
    takeoff = {'trajectory.start': 'takeoff'}
    bridge = _node('mavlink_bridge', mavlink, wall_clock)
    actions = [DeclareLaunchArgument(name, default_value=default, description=text,
                                     **({'choices': choices} if choices else {}))
               for name, (default, text, choices) in ARGUMENTS.items()]
    actions += [
        _node('recorder', IfCondition(recording),
              {'output_dir': arg['bag_dir'], 'storage': arg['storage'],
               'scenario_file': arg['scenario']}),
        _node('guidance', sim_separate),
        _node('guidance', mavlink_separate, wall_clock, takeoff),
        _node('position_control', sim_separate),
        _node('position_control', mavlink_separate, wall_clock),
        _node('attitude_control', sim_separate),
        _node('mixer', sim_separate),
        _node('control_chain', sim_composed),
        _node('control_chain', mavlink_composed, wall_clock, takeoff,
              arguments=('--nodes', 'guidance,position_control')),
        OpaqueFunction(function=_simulator, condition=sim),
        bridge,
        OpaqueFunction(function=_test_vehicle, condition=IfCondition(AndSubstitution(
            EqualsSubstitution(arg['plant'], 'mavlink'), arg['test_vehicle']))),
    ]
    # the end of the run ends the launch (the recorder closes its bag on SIGINT)
    actions.append(_shutdown_on_exit('mavlink_bridge', bridge))
    return LaunchDescription(actions)
