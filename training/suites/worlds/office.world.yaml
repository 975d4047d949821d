# A hand-made office floor, 12 x 8 m: a 1.5 m corridor (y 3.25..4.75) between two rows of
# rooms, 0.9 m doors, desks, a pillar and a filing cabinet. Used by training/suites/office.yaml.
bounds: [0.0, 0.0, 12.0, 8.0]
obstacles:
  - {type: wall, name: outer_south, start: [0.0, 0.0], end: [12.0, 0.0], thickness: 0.1}
  - {type: wall, name: outer_east, start: [12.0, 0.0], end: [12.0, 8.0], thickness: 0.1}
  - {type: wall, name: outer_north, start: [12.0, 8.0], end: [0.0, 8.0], thickness: 0.1}
  - {type: wall, name: outer_west, start: [0.0, 8.0], end: [0.0, 0.0], thickness: 0.1}
  # corridor, south side: doors at x 2.0-2.9 and 8.0-8.9
  - {type: wall, name: south_1, start: [0.0, 3.25], end: [2.0, 3.25], thickness: 0.1}
  - {type: wall, name: south_2, start: [2.9, 3.25], end: [8.0, 3.25], thickness: 0.1}
  - {type: wall, name: south_3, start: [8.9, 3.25], end: [12.0, 3.25], thickness: 0.1}
  # corridor, north side: doors at x 4.0-4.9 and 10.0-10.9
  - {type: wall, name: north_1, start: [0.0, 4.75], end: [4.0, 4.75], thickness: 0.1}
  - {type: wall, name: north_2, start: [4.9, 4.75], end: [10.0, 4.75], thickness: 0.1}
  - {type: wall, name: north_3, start: [10.9, 4.75], end: [12.0, 4.75], thickness: 0.1}
  # partitions between rooms
  - {type: wall, name: partition_south, start: [6.0, 0.0], end: [6.0, 3.25], thickness: 0.1}
  - {type: wall, name: partition_north, start: [7.0, 4.75], end: [7.0, 8.0], thickness: 0.1}
  # furniture
  - {type: box, name: desk_sw, center: [4.2, 1.2], size: [1.4, 0.7]}
  - {type: box, name: desk_se, center: [10.2, 1.0], size: [0.7, 1.4]}
  - {type: box, name: desk_nw, center: [2.0, 6.8], size: [1.6, 0.7]}
  - {type: box, name: desk_ne, center: [8.6, 6.6], size: [1.2, 0.8], angle: 0.3}
  - {type: box, name: cabinet, center: [5.5, 7.6], size: [0.8, 0.4]}
  - {type: circle, name: pillar, center: [6.5, 3.55], radius: 0.1}
  - {type: circle, name: bin, center: [11.5, 2.8], radius: 0.2}
robots:
  - {name: robot, model: ../../../box2d_sim/models/robot.model.yaml, pose: [1.0, 1.0, 0.0]}
