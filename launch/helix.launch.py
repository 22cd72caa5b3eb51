"""ros2 launch quad_geometric_control helix.launch.py [scenario:=...] [namespace:=/uav1]

The same graph qgc-bringup starts: guidance, position_control, attitude_control, mixer,
simulator and recorder, each its own process, all with the scenario parameter file.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

NODES = ('guidance', 'position_control', 'attitude_control', 'mixer', 'simulator')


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
    ]
    actions += [Node(package='quad_geometric_control', executable=n, name=n,
                     namespace=namespace, parameters=[scenario], output='screen')
                for n in NODES]
    actions.append(Node(package='quad_geometric_control', executable='recorder', name='recorder',
                        namespace=namespace, parameters=[scenario, {'output_dir': record}],
                        output='screen'))
    return LaunchDescription(actions)
