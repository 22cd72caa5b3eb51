"""ros2 launch quad_geometric_control helix.launch.py [scenario:=...] [namespace:=/uav1]
[compose:=true]

The same graph qgc-bringup starts: guidance, position_control, attitude_control, mixer,
simulator and recorder, each its own process, all with the scenario parameter file.
With compose:=true the four chain nodes run in one process on one executor (the
control_chain executable, ros/control_chain.py), like qgc-bringup --compose.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition, UnlessCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

CHAIN = ('guidance', 'position_control', 'attitude_control', 'mixer')


def generate_launch_description():
    share = get_package_share_directory('quad_geometric_control')
    scenario = LaunchConfiguration('scenario')
    namespace = LaunchConfiguration('namespace')
    record = LaunchConfiguration('bag_dir')
    actions = [
        DeclareLaunchArgument('scenario',
                              default_value=os.path.join(share, 'config', 'paper_helix.yaml')),
        DeclareLaunchArgument('namespace', default_value=''),
        DeclareLaunchArgument('bag_dir', default_value='qgc_bag'),
        DeclareLaunchArgument('compose', default_value='false',
                              description='the four chain nodes in one process'),
    ]
    separate = UnlessCondition(LaunchConfiguration('compose'))
    actions += [Node(package='quad_geometric_control', executable=n, name=n,
                     namespace=namespace, parameters=[scenario], output='screen',
                     condition=separate)
                for n in CHAIN]
    # no name=: it would rename all four nodes of the process to one name
    actions.append(Node(package='quad_geometric_control', executable='control_chain',
                        namespace=namespace, parameters=[scenario], output='screen',
                        condition=IfCondition(LaunchConfiguration('compose'))))
    actions.append(Node(package='quad_geometric_control', executable='simulator',
                        name='simulator', namespace=namespace, parameters=[scenario],
                        output='screen'))
    actions.append(Node(package='quad_geometric_control', executable='recorder', name='recorder',
                        namespace=namespace, parameters=[scenario, {'output_dir': record}],
                        output='screen'))
    return LaunchDescription(actions)
