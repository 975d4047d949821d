# A move_base local costmap as a robot's navigation package has it (costmap_2d names,
# layered plugins, TurtleBot style), here for the simulator's robot: round, 0.2 m, one
# 180-degree lidar on `scan`. costmap_node reads it with
#   rosrun drl_local_planner costmap_node _costmap_yaml:=$(rospack find drl_local_planner)/config/local_costmap_params.yaml
# or, in a launch file, <rosparam file="..." command="load"/> inside the node. Keys that
# have no effect in costmap_node (here update_frequency and publish_frequency) are named in
# a warning at start; none of them stops the node.
local_costmap:
  global_frame: odom
  robot_base_frame: base_link
  update_frequency: 5.0       # costmap_node updates with every scan instead
  publish_frequency: 5.0      # and publishes with every update
  transform_tolerance: 0.3
  rolling_window: true
  width: 6.0
  height: 6.0
  resolution: 0.1

  robot_radius: 0.2
  footprint_padding: 0.0

  plugins:
    - {name: obstacle_layer, type: "costmap_2d::ObstacleLayer"}
    - {name: inflation_layer, type: "costmap_2d::InflationLayer"}

  obstacle_layer:
    enabled: true
    obstacle_range: 2.5
    raytrace_range: 3.0
    track_unknown_space: false
    observation_sources: scan
    scan:
      data_type: LaserScan
      topic: scan
      marking: true
      clearing: true
      observation_persistence: 0.0

  inflation_layer:
    enabled: true
    inflation_radius: 0.55
    cost_scaling_factor: 10.0
