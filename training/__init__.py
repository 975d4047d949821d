"""training: Gym envs, D3QN + prioritized replay + curriculum, baselines, evaluation."""
