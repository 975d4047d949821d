# A 10 x 10 m room with ten obstacles and three people.
bounds: [0.0, 0.0, 10.0, 10.0]
obstacles:
  - {type: wall, name: wall_south, start: [0.0, 0.0], end: [10.0, 0.0], thickness: 0.1}
  - {type: wall, name: wall_east, start: [10.0, 0.0], end: [10.0, 10.0], thickness: 0.1}
  - {type: wall, name: wall_north, start: [10.0, 10.0], end: [0.0, 10.0], thickness: 0.1}
  - {type: wall, name: wall_west, start: [0.0, 10.0], end: [0.0, 0.0], thickness: 0.1}
  - {type: box, name: shelf_1, center: [2.5, 7.5], size: [1.6, 0.4]}
  - {type: box, name: shelf_2, center: [7.0, 8.2], size: [0.4, 1.4]}
  - {type: box, name: crate_1, center: [4.2, 4.0], size: [0.6, 0.6], angle: 0.4}
  - {type: box, name: crate_2, center: [7.8, 3.1], size: [0.5, 0.8], angle: -0.3}
  - {type: box, name: table, center: [5.5, 6.3], size: [1.0, 0.7]}
  - {type: circle, name: pillar_1, center: [3.0, 2.2], radius: 0.25}
  - {type: circle, name: pillar_2, center: [6.5, 1.5], radius: 0.3}
  - {type: circle, name: bin, center: [8.6, 5.6], radius: 0.2}
  - {type: polygon, name: cabinet, points: [[1.2, 4.6], [2.0, 4.4], [2.2, 5.2], [1.4, 5.5]]}
  - {type: wall, name: partition, start: [5.0, 9.9], end: [5.0, 8.3], thickness: 0.1}
robots:
  - {name: robot, model: ../models/robot.model.yaml, pose: [1.0, 1.0, 0.0]}
moving_obstacles:
  count: 3
  radius: 0.25
  speed: [0.3, 1.0]
  bounds: [0.5, 0.5, 9.5, 9.5]
