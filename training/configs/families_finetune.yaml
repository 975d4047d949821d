# Family fine-tune of the shipped model: warm-start from drl_local_planner/models/d3qn.pt and
# go on in a mix of the training world families (clutter, warehouse aisles, U-traps; posts and
# office stay held out for testing), with a low learning rate and little exploration.
# Why: the shipped model stalls at long walls it never met in clutter training (the greedy
# policy alternates in-place turns where its Q values are flat; README "Why the learned planner
# stalls"). Experiencing those walls, and its own loops there, under low epsilon is the fix
# this run tests. Validation (seeds 50000+, never the test seeds) picks model_best_fp16.pt.
#   python -m training train training/configs/families_finetune.yaml   (--resume to go on)
run_dir: output/train/families_finetune
init_from: drl_local_planner/models/d3qn.pt
init_replay: false
total_steps: 200000
num_envs: 8
seed: 2
checkpoint_every: 10000
log_every: 2000
eval_every: 10000
eval_episodes: 30
eval_seed: 50000
eval_sets: [static, moving, warehouse, traps]
d3qn:
  lr: 0.0001
  gamma: 0.99
  batch_size: 64
  replay_capacity: 200000
  learning_starts: 5000
  train_every: 8
  target_sync_every: 1000
  epsilon_start: 0.1
  epsilon_end: 0.02
  epsilon_decay_steps: 40000
  per_alpha: 0.6
  per_beta_start: 0.7
  per_beta_steps: 200000
  per_eps: 1.0e-6
  grad_clip: 10.0
  double: true
  num_threads: 2
curriculum:
  threshold: 0.8
  window: 100
  min_episodes: 200
  stages:
    - {num_static_obstacles: 12, num_moving_obstacles: 3, min_goal_distance: 2.0, max_goal_distance: 6.0, family: [clutter, clutter, warehouse, traps]}
env: {}
