cmake_minimum_required(VERSION 3.0.2)
project(box2d_sim)

find_package(catkin REQUIRED COMPONENTS message_generation std_msgs geometry_msgs)

catkin_python_setup()

add_message_files(FILES Collision.msg)
add_service_files(FILES Reset.srv Step.srv)
generate_messages(DEPENDENCIES std_msgs geometry_msgs)

catkin_package(CATKIN_DEPENDS message_runtime std_msgs geometry_msgs)

catkin_install_python(PROGRAMS scripts/sim_node
  DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})

install(DIRECTORY worlds models launch
  DESTINATION ${CATKIN_PACKAGE_SHARE_DESTINATION})
