# Static geometry from a map_server map (three rooms and a corridor); bounds come from it.
map: maps/example_map.yaml
robots:
  - {name: robot, model: ../models/robot.model.yaml, pose: [1.5, 1.5, 0.0]}
moving_obstacles:
  count: 2
  radius: 0.25
  speed: [0.3, 0.8]
