<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>periwave_ros</name>
  <version>0.1.0</version>
  <description>
    ROS 2 control for the 5-module cable-driven peristaltic-wave robot: gait generator,
    cable kinematics, Dynamixel bridge, a virtual Protocol 2.0 servo bus, and MCAP trial bags.
  </description>
  <maintainer email="maintainers@periwave-ros.org">periwave_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-serial</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-pandas</exec_depend>
  <!-- the ROBOTIS SDK is released for Jazzy as the ROS package dynamixel_sdk -->
  <exec_depend>dynamixel_sdk</exec_depend>
  <!-- pip-only: these Python distributions have no rosdep key we could confirm; they are
       installed with pip (setup.py install_requires, requirements.txt, the README):
       mcap mcap-ros2-support rosbags mujoco dask[distributed] optuna cma foxglove-sdk
       (and, for the tests, websocket-client) -->
  <!-- launch/periwave.launch.py: launch_ros's lifecycle events; `ros2 service call` for the
       virtual robot's calibration -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ros2service</exec_depend>

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>ament_xmllint</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
