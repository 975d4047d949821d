# Chen et al. 2020, Table 1: lr 5e-4, gamma 0.99, replay 2e5, minibatch 1024, episode 300,
# exploration 1 -> 0.1, Adam. The paper does not give the update rate, target sync, decay
# length or curriculum thresholds: those below are ours. Sized for a GPU-class machine
# (one update at batch 1024 takes ~0.5 s on 2 CPU threads; see training/configs/cpu.yaml).
run_dir: output/train/paper
total_steps: 2000000
num_envs: 8
seed: 0
checkpoint_every: 50000
log_every: 5000
d3qn:
  lr: 0.0005
  gamma: 0.99
  batch_size: 1024
  replay_capacity: 200000
  learning_starts: 10000
  train_every: 4
  target_sync_every: 1000
  epsilon_start: 1.0
  epsilon_end: 0.1
  epsilon_decay_steps: 500000
  per_alpha: 0.6
  per_beta_start: 0.4
  per_beta_steps: 2000000  # = total_steps: the horizon beta had when it followed total_steps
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
env: {}  # training.envs.NavEnvConfig fields (reward, max_steps, ...); defaults are the paper's
