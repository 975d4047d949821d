cmake_minimum_required(VERSION 3.0.2)
project(drl_local_planner)

find_package(catkin REQUIRED COMPONENTS dynamic_reconfigure)

catkin_python_setup()

# The dynamic_reconfigure descriptions the nodes serve: drl_local_planner.cfg.PlannerConfig
# and drl_local_planner.cfg.CostmapConfig (devel space).
generate_dynamic_reconfigure_options(cfg/Planner.cfg cfg/Costmap.cfg)

catkin_package(CATKIN_DEPENDS dynamic_reconfigure)

catkin_install_python(PROGRAMS
  scripts/costmap_node
  scripts/planner_node
  scripts/bringup
  scripts/bag_eval
  DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})

install(DIRECTORY rviz models config launch
  DESTINATION ${CATKIN_PACKAGE_SHARE_DESTINATION})
