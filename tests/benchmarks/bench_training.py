"""Training benchmarks (issue targets in brackets); printed, never asserted.

- env steps/s, in-process (costmap + observation), without and with the policy  [>= 1,000/s]
- env steps/s through the ROS bridge (lock-step sim_node + costmap_node), one world  [>= 150/s]
- gradient updates/s of the paper's network at batch 1024 (paper) and 64 (cpu config)
- replay memory for 2e5 transitions
- wall time per 100k env steps of training with the cpu config (measured over a short run
  after learning starts, then scaled)
"""

from __future__ import annotations

import tempfile
import time
from typing import Dict

import numpy as np

from tests.rosgraph_harness import RosGraph

SCENARIO = {"generate": True, "num_static_obstacles": 12, "num_moving_obstacles": 3}


def _drive(env, steps: int, act) -> float:
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    start = time.perf_counter()
    for _ in range(steps):
        obs, _, term, trunc, _ = env.step(act(obs, rng))
        if term or trunc:
            obs, _ = env.reset()
    return steps / (time.perf_counter() - start)


def _random(obs, rng):
    return int(rng.integers(28))


def _greedy_policy():
    import torch

    from drl_local_planner.architecture import ArchitectureConfig
    from drl_local_planner.observation import Observation
    from drl_local_planner.q_policy import QPolicy
    from drl_local_planner.qnetwork import DuelingQNetwork

    torch.manual_seed(0)
    policy = QPolicy(DuelingQNetwork(ArchitectureConfig()), backend="torch", num_threads=1)

    def act(obs, rng):
        return int(np.argmax(policy.q_values(Observation(obs["maps"], obs["vector"]))))

    return act


def bench_envs(graph: RosGraph, rospy, steps: int = 1500) -> Dict[str, float]:
    from training.envs import InProcessNavEnv, NavEnvConfig
    from training.ros_env import RosBridgeNavEnv

    cfg = NavEnvConfig(sim=dict(SCENARIO))
    local = InProcessNavEnv(cfg)
    out = {
        "in_process_steps_per_s": _drive(local, steps, _random),
        "in_process_with_policy_steps_per_s": _drive(local, steps // 3, _greedy_policy()),
    }
    with tempfile.TemporaryDirectory() as tmp:
        from pathlib import Path

        bridge = RosBridgeNavEnv("/bench_bridge", cfg, start_world=True, log_dir=Path(tmp))
        try:
            out["ros_bridge_steps_per_s"] = _drive(bridge, steps // 3, _random)
            out["ros_bridge_with_policy_steps_per_s"] = _drive(bridge, steps // 5, _greedy_policy())
        finally:
            bridge.close()
    return out


def bench_updates() -> Dict[str, float]:
    import torch

    from training.d3qn import D3QNAgent, D3QNConfig
    from training.replay import PrioritizedReplay, replay_nbytes

    torch.set_num_threads(2)
    out: Dict[str, float] = {"replay_2e5_gb": replay_nbytes(200_000, 60, 4) / 1e9}
    rng = np.random.default_rng(0)
    for batch, repeats in ((64, 10), (1024, 3)):
        agent = D3QNAgent(D3QNConfig(batch_size=batch, num_threads=2))
        replay = PrioritizedReplay(4096, num_envs=1, seed=0)
        first = rng.random((1, 60, 60), dtype=np.float32)
        obs = {"maps": np.repeat(first, 3, axis=0), "vector": np.zeros(4, np.float32)}
        for k in range(2048):
            nxt = {
                "maps": np.concatenate(
                    [obs["maps"][1:], rng.random((1, 60, 60), dtype=np.float32)]
                ),
                "vector": np.zeros(4, np.float32),
            }
            replay.add(0, obs, int(k % 28), -5.0, nxt, False, False)
            obs = nxt
        start = time.perf_counter()
        for _ in range(repeats):
            sample = replay.sample(batch, 0.4)
            result = agent.update(sample)
            replay.update_priorities(sample.indices, result["td_errors"])
        out[f"updates_per_s_batch_{batch}"] = repeats / (time.perf_counter() - start)
    return out


def bench_training_wall(steps: int = 1500) -> Dict[str, float]:
    import yaml

    from training.trainer import TrainConfig, train

    with open("training/configs/cpu.yaml") as handle:
        raw = yaml.safe_load(handle)
    with tempfile.TemporaryDirectory() as tmp:
        raw.update(run_dir=f"{tmp}/run", checkpoint_every=10**9, log_every=500)
        raw["d3qn"]["learning_starts"] = 500
        cfg = TrainConfig.from_dict(raw)
        train(cfg, total_steps=500, progress=False)  # fill the replay past learning_starts
        start = time.perf_counter()
        train(cfg, resume=True, total_steps=500 + steps, progress=False)
        rate = steps / (time.perf_counter() - start)
    return {"train_env_steps_per_s": rate, "wall_min_per_100k_steps": 100_000 / rate / 60}


def run(graph: RosGraph, rospy) -> Dict[str, Dict[str, float]]:
    from tests.benchmarks.bench_sim import print_result

    results = {"envs": bench_envs(graph, rospy)}
    print_result("env steps/s (12 static + 3 moving obstacles)", results["envs"])
    results["updates"] = bench_updates()
    print_result("gradient updates of the paper's network (2 threads)", results["updates"])
    results["training"] = bench_training_wall()
    print_result("training with training/configs/cpu.yaml", results["training"])
    return results
