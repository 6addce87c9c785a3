<?xml version="1.0"?>
<package format="2">
  <name>mocomp</name>
  <version>0.1.0</version>
  <description>
    OCT-guided motion compensation for robotic subretinal injection: the
    closed loop (B-scans and robot pose in, tip velocities out) as a ROS 1
    node, and a digital twin of the OCT and the robot for bench tests. The
    node is the `mocomp` binary (Rust, built with cargo); this package only
    gives roslaunch its name, its launch files and a wrapper that finds the
    binary.
  </description>
  <maintainer email="mocomp@example.org">mocomp developers</maintainer>
  <license>MIT OR Apache-2.0</license>
  <buildtool_depend>catkin</buildtool_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
</package>
