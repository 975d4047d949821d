"""drl_local_planner: map-based DRL local planner (pure core + thin ROS nodes)."""
