cmake_minimum_required(VERSION 3.0.2)
project(drl_local_planner)

find_package(catkin REQUIRED)

catkin_python_setup()

catkin_package()

catkin_install_python(PROGRAMS
  scripts/costmap_node
  scripts/planner_node
  scripts/bringup
  scripts/bag_eval
  DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})

install(DIRECTORY rviz models config launch
  DESTINATION ${CATKIN_PACKAGE_SHARE_DESTINATION})
