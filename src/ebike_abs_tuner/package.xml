<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>ebike_abs_tuner</name>
  <version>0.1.0</version>
  <description>Episodes, genetic-algorithm tuning, rosbag2 recording, offline analysis and the braking_test main job of ebike-abs.</description>
  <maintainer email="maintainers@ebike-abs.invalid">ebike-abs maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>ebike_abs_msgs</exec_depend>
  <exec_depend>ebike_abs_plant</exec_depend>
  <exec_depend>ebike_abs_controller</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-ruamel.yaml</exec_depend>
  <!-- rosbags is on PyPI only (pip install rosbags); see README -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
