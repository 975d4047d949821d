# A tour of box2d_sim/worlds/default.world.yaml for `rosrun drl_local_planner bringup`.
# The robot starts at (1, 1) facing +x; every goal is in free space, at least 0.75 m from
# the static geometry (tests/test_bringup.py checks this against the world file).
frame: map
goals:
  - [4.5, 1.5]   # east, past pillar_1
  - [8.5, 2.0]   # south-east corner, beside crate_2
  - [7.5, 5.0]   # north, between crate_2 and the bin
  - [3.8, 6.0]   # west, past the table
  - [1.5, 2.5]   # back south, beside the cabinet
