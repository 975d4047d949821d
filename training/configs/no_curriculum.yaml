# The paper's "normal DQN" baseline: training/configs/cpu.yaml with one stage, the final one
# (12 static + 3 moving obstacles, goals 2-6 m) from the first episode.
run_dir: output/train/no_curriculum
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
    - {num_static_obstacles: 12, num_moving_obstacles: 3, min_goal_distance: 2.0, max_goal_distance: 6.0}
env: {}  # training.envs.NavEnvConfig fields (reward, max_steps, ...); defaults are the paper's
