# Cafeteria (worlds/cafeteria.world.yaml): table and chair legs, 0.025-0.05 m posts. Hand-made.
# ref_length: the A* plan on the static map for a 0.2 m robot (0.05 m raster), in metres.
name: cafeteria
tasks:
  - {world: worlds/cafeteria.world.yaml, start: [0.6, 0.6, 0.0], goal: [9.4, 9.4], max_steps: 600, ref_length: 15.30}
  - {world: worlds/cafeteria.world.yaml, start: [0.6, 5.0, 0.0], goal: [9.5, 3.7], max_steps: 500, ref_length: 10.14}
  - {world: worlds/cafeteria.world.yaml, start: [5.5, 0.5, 1.57], goal: [5.5, 9.5], max_steps: 500, ref_length: 9.01}
  - {world: worlds/cafeteria.world.yaml, start: [9.4, 0.6, 2.3], goal: [0.6, 9.0], max_steps: 600, ref_length: 14.97}
  - {world: worlds/cafeteria.world.yaml, start: [3.1, 6.3, 0.0], goal: [7.9, 1.2], max_steps: 500, ref_length: 8.91}
  - {world: worlds/cafeteria.world.yaml, start: [0.6, 8.8, -0.5], goal: [9.5, 6.3], max_steps: 500, ref_length: 10.88}
