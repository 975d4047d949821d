# training/configs/paper.yaml (batch 1024, Table 1) distributed Ape-X style (training.apex) on
# one GPU machine: 14 actor processes of 8 envs and a CUDA learner. Run by tools/gpu_train.sh.
# With 14 actors (num_actors > 1) exploration is Ape-X's per-actor epsilon 0.4 ** (1 + 7 i / 13),
# not the paper's 1 -> 0.1 schedule (epsilon_* below apply to a single actor only).
run_dir: output/train/apex_gpu
total_steps: 2000000
num_envs: 8
seed: 0
checkpoint_every: 250000  # a checkpoint writes the 0.73 GB replay: not every few seconds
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
  num_threads: 4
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
ray:
  num_actors: 14       # one core each on a 16-core machine; the learner and Ray have the rest
  envs_per_actor: 8
  chunk_steps: 16
  weight_sync_every: 10
  max_update_lag: null  # Ape-X: actors never wait for the learner; the replay ratio follows the speeds
  learner_device: auto  # CUDA when torch sees a GPU
env: {}  # training.envs.NavEnvConfig fields (reward, max_steps, ...); defaults are the paper's
