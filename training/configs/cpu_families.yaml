# The mirror recipe (cpu.yaml with d3qn.mirror=0.5, RESULTS.md "Three training seeds") on
# the family mix: warehouse aisles in the fourth stage, aisles and U-traps in the last, as
# families.yaml places them, and nothing else changed (1-step returns, constant rate), so
# that a run compares with the mirror run of the same seed. posts and office stay held
# out for testing (the trainer refuses them in training and validation).
# Why: the time-without-progress cost taught nothing because the training family rarely
# holds the robot still (RESULTS.md "A cost on the time without progress"); traps and
# aisles are where the deployed planner stalls, and this puts them in training.
# Validation (seeds 50000+, 20 tasks per set, never the test seeds) picks
# model_best_fp16.pt over the training families, traps and aisles included.
#   python -m training train training/configs/cpu_families.yaml --set seed=1
run_dir: output/train/cpu_families
total_steps: 300000
num_envs: 8
seed: 0
checkpoint_every: 20000
log_every: 2000
eval_every: 20000
eval_episodes: 20
eval_seed: 50000
eval_sets: [static, moving, warehouse, traps]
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
  mirror: 0.5
  num_threads: 2
curriculum:
  threshold: 0.8
  window: 100
  min_episodes: 200
  stages:
    - {num_static_obstacles: 2, num_moving_obstacles: 0, min_goal_distance: 1.0, max_goal_distance: 2.0}
    - {num_static_obstacles: 4, num_moving_obstacles: 0, min_goal_distance: 1.0, max_goal_distance: 3.0}
    - {num_static_obstacles: 6, num_moving_obstacles: 1, min_goal_distance: 1.5, max_goal_distance: 4.0}
    - {num_static_obstacles: 9, num_moving_obstacles: 2, min_goal_distance: 2.0, max_goal_distance: 5.0, family: [clutter, clutter, warehouse]}
    - {num_static_obstacles: 12, num_moving_obstacles: 3, min_goal_distance: 2.0, max_goal_distance: 6.0, family: [clutter, clutter, warehouse, traps]}
env: {}  # training.envs.NavEnvConfig fields (reward, max_steps, ...); defaults are the paper's
