<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>ebike_abs_plant</name>
  <version>0.1.0</version>
  <description>Simulated e-bike front-wheel braking hardware: plant physics, wheel-speed sensor, valve actuator.</description>
  <maintainer email="maintainers@ebike-abs.invalid">ebike-abs maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>ebike_abs_msgs</exec_depend>
  <exec_depend>ebike_abs_controller</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- numba is on PyPI only (pip install numba); see README "Using an apt-installed ROS 2 Jazzy" -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
