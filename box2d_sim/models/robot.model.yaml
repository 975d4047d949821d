# Differential-drive robot of the paper's setting: round base, 180-degree laser.
footprint: {type: circle, radius: 0.2}
plugins:
  - type: diff_drive
    name: drive
    max_linear: 1.0         # m/s
    min_linear: -0.2        # m/s; reverse, slowly: planner_node's back-off recovery (the
                            # safety layer keeps every planner's own command at v >= 0)
    max_angular: 1.5        # rad/s
    max_linear_accel: 1.0   # m/s^2
    max_angular_accel: 3.0  # rad/s^2
    cmd_timeout: 0.5        # s of sim time without cmd_vel -> stop
  - type: lidar
    name: laser
    frame: laser
    offset: [0.1, 0.0, 0.0]
    fov: 3.141592653589793  # 180 degrees, centred forward
    beams: 360
    range_min: 0.05
    range_max: 10.0
    update_rate: 5.0        # one scan per 0.2 s control period
    noise_std: 0.0
