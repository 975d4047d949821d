<?xml version="1.0"?>
<package format="2">
  <name>box2d_sim</name>
  <version>0.1.0</version>
  <description>A fast 2-D Box2D simulator for differential-drive robots (diff drive, lidar,
    moving obstacles) that speaks the Gazebo/flatland ROS contract: scan, odom, tf, clock,
    map, plus lock-step ~reset/~step services for training.</description>
  <maintainer email="dev@example.com">DRL local planner team</maintainer>
  <license>BSD-3-Clause</license>
  <buildtool_depend>catkin</buildtool_depend>
  <build_depend>message_generation</build_depend>
  <depend>std_msgs</depend>
  <depend>geometry_msgs</depend>
  <exec_depend>message_runtime</exec_depend>
  <exec_depend>rospy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
</package>
