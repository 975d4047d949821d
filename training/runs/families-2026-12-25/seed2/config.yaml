run_dir: output/train/families_seed2
total_steps: 300000
num_envs: 8
seed: 2
d3qn:
  lr: 0.0005
  lr_end: null
  lr_decay_start: 0
  lr_decay_steps: 1
  gamma: 0.99
  batch_size: 64
  replay_capacity: 200000
  learning_starts: 2000
  train_every: 8
  target_sync_every: 1000
  epsilon_start: 1.0
  epsilon_end: 0.1
  epsilon_decay_steps: 50000
  per_alpha: 0.6
  per_beta_start: 0.4
  per_beta_steps: 300000
  per_eps: 1.0e-06
  grad_clip: 10.0
  double: true
  huber_delta: 1.0
  num_threads: 1
  n_step: 1
  mirror: 0.5
  bf16: false
curriculum:
  stages:
  - num_static_obstacles: 2
    num_moving_obstacles: 0
    min_goal_distance: 1.0
    max_goal_distance: 2.0
  - num_static_obstacles: 4
    num_moving_obstacles: 0
    min_goal_distance: 1.0
    max_goal_distance: 3.0
  - num_static_obstacles: 6
    num_moving_obstacles: 1
    min_goal_distance: 1.5
    max_goal_distance: 4.0
  - num_static_obstacles: 9
    num_moving_obstacles: 2
    min_goal_distance: 2.0
    max_goal_distance: 5.0
    family:
    - clutter
    - clutter
    - warehouse
  - num_static_obstacles: 12
    num_moving_obstacles: 3
    min_goal_distance: 2.0
    max_goal_distance: 6.0
    family:
    - clutter
    - clutter
    - warehouse
    - traps
  threshold: 0.8
  window: 100
  min_episodes: 200
env: {}
checkpoint_every: 20000
log_every: 2000
stats_window: 100
keep_checkpoints: 2
init_from: null
init_replay: true
eval_every: 20000
eval_episodes: 20
eval_seed: 50000
eval_sets:
- static
- moving
- warehouse
- traps
ray: null
