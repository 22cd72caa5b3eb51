"""ament_python package quad_geometric_control.

ROS 2 wheels (rclpy and the message packages) are deliberately NOT in install_requires:
on a machine with a ROS 2 install they come from the system and pip copies would clash.
On a machine without ROS, `scripts/setup.sh` installs them from requirements-kilted.txt or
requirements-jazzy.txt.

The configs: config/*.yaml is the one copy in the source tree. data_files install it to
share/quad_geometric_control/config (colcon, the ament index); build_py also copies it
into the built package (quad_geometric_control/config/), so a wheel carries it as package
data. quad_geometric_control/configs.py finds it in either place, or in the checkout.
"""
from glob import glob
from pathlib import Path

from setuptools import find_packages, setup
from setuptools.command.build_py import build_py

package_name = 'quad_geometric_control'

# (ROS executable name, module:function) -- what `ros2 run quad_geometric_control NAME` finds.
ROS_EXECUTABLES = [
    ('guidance', 'quad_geometric_control.ros.guidance_node:main'),
    ('position_control', 'quad_geometric_control.ros.position_control_node:main'),
    ('attitude_control', 'quad_geometric_control.ros.attitude_control_node:main'),
    ('mixer', 'quad_geometric_control.ros.mixer_node:main'),
    ('simulator', 'quad_geometric_control.ros.simulator_node:main'),
    # these two need pip-only packages (rosbags, pymavlink): their entry points say so in
    # one line when it is missing (ros/entry.py)
    ('recorder', 'quad_geometric_control.ros.entry:recorder'),
    ('mavlink_bridge', 'quad_geometric_control.ros.entry:mavlink_bridge'),
]
CLI = [
    ('qgc-sim', 'quad_geometric_control.tools.sim_cli:main'),
    ('qgc-bringup', 'quad_geometric_control.tools.bringup:main'),
    ('qgc-waypoints', 'quad_geometric_control.tools.waypoints_cli:main'),
    ('qgc-analyze', 'quad_geometric_control.tools.analyze_cli:main'),
    ('qgc-bench', 'quad_geometric_control.tools.bench:main'),
    ('qgc-robustness', 'quad_geometric_control.tools.experiments.robustness_report:main'),
    ('qgc-doa', 'quad_geometric_control.tools.experiments.doa_study:main'),
    ('qgc-compare', 'quad_geometric_control.tools.experiments.compare_laws:main'),
    ('qgc-px4-compare', 'quad_geometric_control.tools.px4_compare:main'),
    ('qgc-vehicle', 'quad_geometric_control.sim.vehicle_endpoint:main'),
]

# The numpy/scipy range we support and test: the oldest end in CI's Jazzy run
# (constraints-oldest.txt), the newest in its Kilted run (constraints.txt).
INSTALL_REQUIRES = [
    'setuptools',
    'numpy>=1.24,<3',
    'scipy>=1.10,<2',
    'pyyaml>=6,<7',
    'matplotlib>=3.7,<4',
    'pymavlink>=2.4.40,<3',
    'rosbags>=0.11.9,<0.12',
    'mcap>=1.1,<2',          # qgc-analyze: reading what a killed recorder left
]


class BuildPyWithConfigs(build_py):
    """build_py that also puts config/*.yaml into the built package (package data)."""

    def run(self):
        super().run()
        if getattr(self, 'editable_mode', False):   # editable: the checkout's config/
            return
        target = Path(self.build_lib) / package_name / 'config'
        self.mkpath(str(target))
        for f in sorted(glob('config/*.yaml')):
            self.copy_file(f, str(target / Path(f).name))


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
    install_requires=INSTALL_REQUIRES,
    cmdclass={'build_py': BuildPyWithConfigs},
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
