# From-scratch training on the family mix: cpu.yaml's recipe and curriculum, with the
# training families (clutter, warehouse aisles, U-traps) in the later stages and 3-step
# returns. posts and office stay held out for testing (the trainer refuses them here).
# Why: the shipped model learned on random clutter only and stalls at the long walls it
# never met (RESULTS.md "Why the learned planner stalls"); fine-tuning it on walls with a
# fresh replay forgot more than it learned (families_finetune.yaml). This run learns walls
# from the start. n-step returns carry the goal reward back past the detour a wall forces.
# Traps come only in the last stage: the curriculum needs 0.8 success to leave a stage, and
# the last stage has no exit to wait for.
# Validation (seeds 50000+, never the test seeds) picks model_best_fp16.pt.
#   python -m training train training/configs/families.yaml   (--resume to go on)
run_dir: output/train/families
total_steps: 400000
num_envs: 8
seed: 0
checkpoint_every: 10000
log_every: 2000
eval_every: 20000
eval_episodes: 30
eval_seed: 50000
eval_sets: [static, moving, warehouse, traps]
d3qn:
  lr: 0.0005
  gamma: 0.99
  n_step: 3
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
  per_beta_steps: 400000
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
    - {num_static_obstacles: 9, num_moving_obstacles: 2, min_goal_distance: 2.0, max_goal_distance: 5.0, family: [clutter, clutter, warehouse]}
    - {num_static_obstacles: 12, num_moving_obstacles: 3, min_goal_distance: 2.0, max_goal_distance: 6.0, family: [clutter, clutter, warehouse, traps]}
env: {}
