# The paper's "DQN trained with noise" (Fig. 6): cpu.yaml with Gaussian range noise of
# 0.1 m std on every lidar beam, in training only (evaluate with --noise 0,0.1,0.2,0.3).
#   python -m training train training/configs/noise.yaml
run_dir: output/train/noise
total_steps: 300000
num_envs: 8
seed: 0
checkpoint_every: 20000
log_every: 2000
d3qn:
  lr: 0.0005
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
  per_beta_steps: 300000  # = total_steps: the horizon beta had when it followed total_steps
  per_eps: 1.0e-6
  grad_clip: 10.0
  double: true
  num_threads: 2
curriculum:
  threshold: 0.8
  window: 100
  min_episodes: 200
  stages:
    - {num_static_obstacles: 2, num_moving_obstacles: 0, min_goal_distance: 1.0, max_goal_distance: 2.0}
    - {num_static_obstacles: 4, num_moving_obstacles: 0, min_goal_distance: 1.0, max_goal_distance: 3.0}
    - {num_static_obstacles: 6, num_moving_obstacles: 1, min_goal_distance: 1.5, max_goal_distance: 4.0}
    - {num_static_obstacles: 9, num_moving_obstacles: 2, min_goal_distance: 2.0, max_goal_distance: 5.0}
    - {num_static_obstacles: 12, num_moving_obstacles: 3, min_goal_distance: 2.0, max_goal_distance: 6.0}
env: {sim: {generate: true, lidar_noise_std: 0.1}}
