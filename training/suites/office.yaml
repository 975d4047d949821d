# Office floor (worlds/office.world.yaml): corridors 1.5 m, doors 0.9 m, desks. Hand-made.
# ref_length: the A* plan on the static map for a 0.2 m robot (drl_local_planner.global_planner,
# 0.05 m raster), in metres.
name: office
tasks:
  - {world: worlds/office.world.yaml, start: [1.0, 1.0, 0.0], goal: [10.5, 6.5], max_steps: 600, ref_length: 13.59}
  - {world: worlds/office.world.yaml, start: [0.8, 4.0, 0.0], goal: [11.2, 4.0], max_steps: 500, ref_length: 10.74}
  - {world: worlds/office.world.yaml, start: [2.0, 6.0, 0.0], goal: [10.0, 2.0], max_steps: 500, ref_length: 10.07}
  - {world: worlds/office.world.yaml, start: [7.5, 1.5, 3.14159], goal: [4.5, 2.5], max_steps: 500, ref_length: 11.43}
  - {world: worlds/office.world.yaml, start: [11.2, 7.2, 3.14159], goal: [1.0, 5.8], max_steps: 600, ref_length: 13.73}
  - {world: worlds/office.world.yaml, start: [5.5, 5.8, -1.57], goal: [3.0, 2.2], max_steps: 300, ref_length: 5.75}
