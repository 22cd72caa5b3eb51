"""ament_python package quad_geometric_control.

ROS 2 wheels (rclpy and the message packages) are deliberately NOT in install_requires:
on a machine with a ROS 2 install they come from the system and pip copies would clash.
On a machine without ROS, `scripts/setup.sh` installs them from requirements.txt.
"""
from glob import glob

from setuptools import find_packages, setup

package_name = 'quad_geometric_control'

# (ROS executable name, module:function) -- what `ros2 run quad_geometric_control NAME` finds.
ROS_EXECUTABLES = [
    ('guidance', 'quad_geometric_control.ros.guidance_node:main'),
    ('position_control', 'quad_geometric_control.ros.position_control_node:main'),
    ('attitude_control', 'quad_geometric_control.ros.attitude_control_node:main'),
    ('mixer', 'quad_geometric_control.ros.mixer_node:main'),
    ('simulator', 'quad_geometric_control.ros.simulator_node:main'),
    ('recorder', 'quad_geometric_control.ros.recorder_node:main'),
    ('mavlink_bridge', 'quad_geometric_control.ros.mavlink_bridge_node:main'),
    ('control_chain', 'quad_geometric_control.ros.control_chain:main'),   # composed mode
]
CLI = [
    ('qgc-sim', 'quad_geometric_control.tools.sim_cli:main'),
    ('qgc-bringup', 'quad_geometric_control.tools.bringup:main'),
    ('qgc-waypoints', 'quad_geometric_control.tools.waypoints_cli:main'),
    ('qgc-analyze', 'quad_geometric_control.tools.analyze_cli:main'),
    ('qgc-bench', 'quad_geometric_control.tools.bench:main'),
    ('qgc-robustness', 'quad_geometric_control.tools.robustness_report:main'),
    ('qgc-doa', 'quad_geometric_control.tools.doa_study:main'),
    ('qgc-compare', 'quad_geometric_control.tools.compare_laws:main'),
    ('qgc-vehicle', 'quad_geometric_control.mavlink.vehicle_endpoint:main'),
]

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        ('share/' + package_name + '/launch', glob('launch/*.py')),
    ],
    install_requires=['setuptools', 'numpy', 'scipy', 'pyyaml', 'matplotlib', 'pymavlink', 'rosbags'],
    zip_safe=True,
    maintainer='quad_geometric_control developers',
    maintainer_email='dev@quad-geometric-control.invalid',
    description='Integrated geometric guidance on SE(3) and finite-time attitude control on SO(3).',
    license='BSD-3-Clause',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [f'{n} = {t}' for n, t in ROS_EXECUTABLES + CLI],
    },
)
