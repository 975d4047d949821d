# The generated test protocol as a suite: the same tasks as `--sets static,moving --episodes
# 2000` (seeds 1,000,000 on, never used for training, validation or selection).
name: test
tasks:
  - {generate: static, seeds: [1000000, 2000]}
  - {generate: moving, seeds: [1000000, 2000]}
