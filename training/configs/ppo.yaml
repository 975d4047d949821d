# The PPO baseline (training/ppo.py, after Long et al. 2018) on 2 CPU cores. PPO settings are
# the usual ones (CleanRL-like defaults: GAE lambda 0.95, clip 0.2, Adam 3e-4, 4 epochs x 4
# minibatches of a 8 x 128 rollout); rewards are scaled by 0.01 for learning only.
# Run: python -m training ppo training/configs/ppo.yaml
run_dir: output/ppo/cpu
total_steps: 500000
num_envs: 8
n_steps: 128
num_minibatches: 4
update_epochs: 4
lr: 0.0003
anneal_lr: false
gamma: 0.99
gae_lambda: 0.95
clip_coef: 0.2
ent_coef: 0.01
vf_coef: 0.5
max_grad_norm: 0.5
normalize_advantages: true
reward_scale: 0.01
beams: 90
history: 3
lookahead: 2.0
seed: 0
num_threads: 1
checkpoint_every: 10
stats_window: 100
# Fixed scenario (InProcessNavEnv.set_curriculum keys): the one no_curriculum.yaml trains on,
# so PPO and the no-curriculum DQN see the same worlds (no curriculum for PPO).
scenario: {num_static_obstacles: 12, num_moving_obstacles: 3, min_goal_distance: 2.0, max_goal_distance: 6.0}
env: {}  # training.envs.NavEnvConfig fields (reward, max_steps, ...); defaults are the paper's
