<?xml version="1.0"?>
<package format="2">
  <name>drl_local_planner</name>
  <version>0.1.0</version>
  <description>A move_base-style local planner driven by a map-based dueling double DQN
    (Chen et al.): costmap generator, global planner, observation builder, Q-network,
    safety layer and the planner node.</description>
  <maintainer email="dev@example.com">DRL local planner team</maintainer>
  <license>BSD-3-Clause</license>
  <buildtool_depend>catkin</buildtool_depend>
  <depend>dynamic_reconfigure</depend>
  <exec_depend>rospy</exec_depend>
  <exec_depend>actionlib</exec_depend>
  <exec_depend>move_base_msgs</exec_depend>
  <exec_depend>map_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>tf2_ros</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>rviz</exec_depend>
  <exec_depend>box2d_sim</exec_depend>
</package>
