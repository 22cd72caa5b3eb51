<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>quad_geometric_control</name>
  <version>0.1.0</version>
  <description>
    Integrated geometric guidance on SE(3) and almost-globally finite-time stable attitude
    control on SO(3) for vehicles with one body-fixed thrust and three torques (quadrotors):
    waypoint guidance, position/thrust-direction control, finite-time attitude control, rotor
    mixing, a Lie group variational integrator simulator, a rosbag2 recorder and a MAVLink
    bridge to PX4 SITL, as separate rclpy nodes.
  </description>
  <maintainer email="dev@quad-geometric-control.invalid">quad_geometric_control developers</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>ament_python</buildtool_depend>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <!-- /tf for RViz (ros/odom_tf.py); a node without it logs that TF is off and runs on -->
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ros2launch</exec_depend>
  <!-- rosdep keys of rosdistro's rosdep/python.yaml: system packages (apt) -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- no system packages: rosdep's pip keys (on Ubuntu 24.04 rosdep's pip needs
       PIP_BREAK_SYSTEM_PACKAGES=1, or install them in a venv: README "On a machine with
       ROS 2"). Only mavlink_bridge needs pymavlink and only recorder/qgc-analyze rosbags;
       without them those two exit with status 2 and one line saying what to install. -->
  <exec_depend>python3-pymavlink-pip</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
