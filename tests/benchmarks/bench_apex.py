"""Training throughput, single process against Ray (training.apex), side by side in one run.

``python -m tests.benchmarks.bench_apex [--seconds 60] [--throttled 1,2,3,4] [--json FILE]``
(not part of ``make bench``: about 12 minutes). Numbers are printed and written, never
asserted. Every run trains ``training/configs/cpu.yaml`` (the paper's network, batch 64, one
update per 8 transitions) on its last curriculum stage only (12 static + 3 moving obstacles,
goals 2-6 m, as in ``make bench``), for ``--seconds`` of training loop each:

- ``reference``: the single-process trainer (training.trainer), 2 and 1 torch threads;
- ``ray N``: N actor processes of 8 envs, the learner in this process (1 torch thread, or
  2 where named), the reference's update schedule (one update per 8 transitions, actors
  held back while the learner owes more than ``max_update_lag`` updates);
- ``ray K, throttled learner``: K actors and a learner that makes no update
  (``train_every`` 1e9, ``max_update_lag`` null): what the actors alone deliver to it.

The machine may be shared: the 1-minute load average after each run is recorded with it
(2.0 is both cores busy), and Ray's actors run at nice 0 like the single-process trainer
(``RAY_worker_niceness``; Ray's own default is 15). Rates are taken from the runs' own
progress rows once learning runs (steps after ``learning_starts`` + one log period), as
env steps and updates per second of wall time.
Alongside, the three figures of the throughput model, each measured alone: env steps/s of
one actor's work (8 envs, the network choosing, 1 thread), seconds per update (batch 64,
1 thread) and seconds per transition the learner spends storing what actors send.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from typing import Any, Dict, List, Optional

import numpy as np
import yaml

LAST_STAGE = {"num_static_obstacles": 12, "num_moving_obstacles": 3, "min_goal_distance": 2.0,
              "max_goal_distance": 6.0}  # fmt: skip
LEARNING_STARTS = 500
NICENESS = "RAY_worker_niceness"  # Ray's name for it (raylet config), not ours to capitalise
LOG_EVERY = 250


def base_config(run_dir: str) -> Dict[str, Any]:
    with open("training/configs/cpu.yaml", encoding="utf-8") as f:
        raw = yaml.safe_load(f)
    raw.update(run_dir=run_dir, total_steps=10**7, checkpoint_every=10**9, log_every=LOG_EVERY,
               keep_checkpoints=1)  # fmt: skip
    raw["d3qn"].update(learning_starts=LEARNING_STARTS, replay_capacity=50_000)
    raw["curriculum"]["stages"] = [dict(LAST_STAGE)]
    return raw


VARIANTS = {
    "reference, 2 threads": {"d3qn": {"num_threads": 2}},
    "reference, 1 thread": {"d3qn": {"num_threads": 1}},
    "ray 1 actor": {"d3qn": {"num_threads": 1}, "ray": {"num_actors": 1}},
    "ray 1 actor, learner 2 threads": {"d3qn": {"num_threads": 2}, "ray": {"num_actors": 1}},
    "ray 2 actors": {"d3qn": {"num_threads": 1}, "ray": {"num_actors": 2}},
}


def throttled(actors: int) -> Dict[str, Any]:
    return {
        "d3qn": {"num_threads": 1, "train_every": 10**9},
        "ray": {"num_actors": actors, "max_update_lag": None},
    }


def merged(raw: Dict[str, Any], over: Dict[str, Any]) -> Dict[str, Any]:
    out = dict(raw)
    for key, value in over.items():
        out[key] = {**out.get(key, {}), **value} if isinstance(value, dict) else value
    return out


def steady_rates(rows: List[Dict[str, float]], warm: int) -> Dict[str, float]:
    """Env steps/s and updates/s over the log rows that start at step >= warm."""
    steps = updates = seconds = 0.0
    for prev, row in zip(rows, rows[1:]):
        if prev["step"] < warm:
            continue
        dstep = row["step"] - prev["step"]
        dt = dstep / row["env_steps_per_s"]
        steps, updates, seconds = (
            steps + dstep,
            updates + row["updates"] - prev["updates"],
            seconds + dt,
        )
    if seconds == 0.0:
        return {"env_steps_per_s": float("nan"), "updates_per_s": float("nan"), "seconds": 0.0}
    return {
        "env_steps_per_s": steps / seconds,
        "updates_per_s": updates / seconds,
        "seconds": seconds,
    }


def run_variant(name: str, over: Dict[str, Any], seconds: float) -> Dict[str, Any]:
    from training.trainer import TrainConfig, train

    with tempfile.TemporaryDirectory(prefix="bench-apex-") as tmp:
        raw = merged(base_config(os.path.join(tmp, "run")), over)
        cfg = TrainConfig.from_dict(raw)
        start = time.perf_counter()
        result = train(cfg, progress=False, time_limit=seconds, command=["bench_apex", name])
        wall = time.perf_counter() - start
    rows = [{k: float(v) for k, v in r.items()} for r in result.rows]
    out = steady_rates(rows, LEARNING_STARTS + LOG_EVERY)
    out.update(steps=result.step, updates=result.updates, call_wall_s=wall,
               load_average_1min_after=os.getloadavg()[0], overrides=over)  # fmt: skip
    return out


def actor_alone(seconds: float = 15.0) -> float:
    """Env steps/s of one actor's work in this process: 8 envs, the network choosing."""
    import torch

    from training.collect import Collector
    from training.d3qn import D3QNConfig, default_network, epsilon_at
    from training.envs import make_vec_env

    torch.set_num_threads(1)
    env = make_vec_env(8, 0)
    env.set_curriculum(dict(LAST_STAGE))
    collector = Collector(env, np.random.default_rng(0))
    collector.reset(seed=0)
    net = default_network()
    d3qn = D3QNConfig()

    @torch.no_grad()
    def q(maps, vector):
        return net(torch.as_tensor(maps), torch.as_tensor(vector)).numpy()

    collector.collect(q, lambda s: 0.1, 4)
    start, steps = time.perf_counter(), 0
    while time.perf_counter() - start < seconds:
        collector.collect(q, lambda s: epsilon_at(s, d3qn), 8)
        steps += 64
    return steps / (time.perf_counter() - start)


def learner_alone(repeats: int = 40) -> Dict[str, float]:
    """Seconds per update (batch 64, 1 thread) and per stored transition (packed chunks)."""
    import torch

    from training.d3qn import D3QNAgent, D3QNConfig
    from training.replay import PrioritizedReplay, Steps

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    t, m, chunks = 8, 8, 60  # tasks of 8 vector steps of 8 envs
    replay = PrioritizedReplay(50_000, num_envs=m, seed=0)
    frames = rng.integers(0, 255, (t * chunks + 1, m, 60, 60), dtype=np.uint8)
    vectors = np.zeros((t, m, 4), np.float32)
    flags = np.zeros((t, m), bool)
    tasks = []
    for c in range(chunks):
        starts = flags.copy()
        starts[0] = c == 0
        obs, nxt = frames[c * t : (c + 1) * t], frames[c * t + 1 : (c + 1) * t + 1]
        actions = rng.integers(0, 28, (t, m))
        rewards = np.full((t, m), -5.0, np.float32)
        tasks.append(Steps(starts, obs, vectors, actions, rewards, nxt, vectors, flags, flags))
    start = time.perf_counter()
    for task in tasks:
        for j in range(m):
            replay.extend(j, task.of_env(j))
    ingest = (time.perf_counter() - start) / (chunks * t * m)
    agent = D3QNAgent(D3QNConfig(batch_size=64, num_threads=1))
    batch = replay.sample(64, 0.4)
    agent.update(batch)
    start = time.perf_counter()
    for _ in range(repeats):
        batch = replay.sample(64, 0.4)
        out = agent.update(batch)
        replay.update_priorities(batch.indices, out["td_errors"])
    update = (time.perf_counter() - start) / repeats
    return {"update_s": update, "ingest_s_per_transition": ingest}


def _git(*args: str) -> Optional[str]:
    try:
        out = subprocess.run(["git", *args], capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return out.stdout.strip()


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.benchmarks.bench_apex")
    parser.add_argument("--seconds", type=float, default=60.0, help="training loop time per run")
    parser.add_argument("--throttled", default="1,2,3,4", help="actor counts, throttled learner")
    parser.add_argument("--json", help="also write the figures to this JSON file")
    args = parser.parse_args(argv)
    command = shlex.join(["python", "-m", "tests.benchmarks.bench_apex", *(argv or sys.argv[1:])])
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    )
    print(f"command: {command}")
    # Ray starts its worker processes at nice 15: on a shared machine they would yield to every
    # other job while the single-process trainer does not. Level terms for the comparison.
    os.environ.setdefault(NICENESS, "0")
    load_before = os.getloadavg()
    model = {"actor_alone_env_steps_per_s": actor_alone()}
    model.update(learner_alone())
    print(
        "model figures, each alone: one actor's work (8 envs, network choosing, 1 thread) "
        f"{model['actor_alone_env_steps_per_s']:.0f} env steps/s; update (batch 64, 1 thread) "
        f"{model['update_s'] * 1e3:.1f} ms; storing "
        f"{model['ingest_s_per_transition'] * 1e6:.0f} us per transition"
    )
    variants = dict(VARIANTS)
    for k in (int(x) for x in args.throttled.split(",") if x):
        variants[f"ray {k} actor{'s' if k > 1 else ''}, throttled learner"] = throttled(k)
    results: Dict[str, Any] = {}
    print(f"{'run':38s} {'env steps/s':>12s} {'updates/s':>10s} {'steps':>8s} {'load 1 min':>10s}")
    for name, over in variants.items():
        results[name] = run_variant(name, over, args.seconds)
        r = results[name]
        print(f"{name:38s} {r['env_steps_per_s']:12.1f} {r['updates_per_s']:10.2f} {r['steps']:8d} "
              f"{r['load_average_1min_after']:10.2f}", flush=True)  # fmt: skip
    record = {
        "command": command,
        "git_commit": _git("rev-parse", "HEAD"),
        "git_dirty": bool(_git("status", "--porcelain")),
        "machine": {
            "arch": platform.machine(),
            "cores": os.cpu_count(),
            "python": platform.python_version(),
        },
        "load_average_1_5_15": {"before": load_before, "after": os.getloadavg()},
        "seconds_per_run": args.seconds,
        "ray_worker_niceness": os.environ[NICENESS],
        "scenario": LAST_STAGE,
        "model": model,
        "runs": results,
    }
    print(f"load average (1, 5, 15 min) before {load_before}, after {os.getloadavg()}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(record, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
