"""The CPU ceiling of our own pieces (issue 13, item 5); printed, never asserted.

Each figure comes with where its time goes (perf_counter around the parts), and where a
switch picks between two ways of doing the same work, both run here, interleaved in the
same run, so that their ratio holds under the load of other jobs (absolute numbers on a
shared 2-core machine do not):

- in-process env step, 12 static + 3 moving obstacles, random actions: steps/s, and the
  share of the simulator (physics + lidar), costmap, observation and resets  [>= 4,000/s]
- 8 in-process envs with the paper's network choosing, one batched forward per vector step
  (training.collect.Collector, 1 thread): fp32 against ``d3qn: {bf16: true}``  [>= 2,000/s]
- the d3qn planner's decision (observation + network + safety layer) on inputs of a running
  env, one env step between decisions so that the network's weights are as cold in the cache
  as at a 5 Hz control rate: fp32 (frozen trace, what planner_node runs) against
  ``QPolicy(bf16=True)``, and how often both pick the same action  [planner_node p50 <= 3 ms;
  the node's own cycle through ROS is in the planner suite]
- one update of the paper's network, batch 64, 2 and 1 threads: the single-tensor Adam that
  torch picks on a CPU (before), the multi-tensor one now used (same numbers, bit for bit),
  and ``d3qn: {bf16: true}``  [<= 35 ms at 2 threads]

    python -m tests.benchmarks cpu [--json FILE]
    python -m tests.benchmarks.bench_cpu [--json FILE]   (no ROS master needed)

``python -m tests.benchmarks.bench_cpu --node-profile FILE`` instead runs planner_node (torch)
through ROS under tools/profiled_node.py, as bench_planner drives it, and writes where its
cycles' time goes to FILE (JSON); ``--update-profile [--json FILE]`` runs torch.profiler over
updates (fp32 and bf16). Neither is part of ``make bench``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

import numpy as np

SCENARIO = {"generate": True, "num_static_obstacles": 12, "num_moving_obstacles": 3}
LAST_STAGE = {"num_static_obstacles": 12, "num_moving_obstacles": 3, "min_goal_distance": 2.0,
              "max_goal_distance": 6.0}  # fmt: skip
"""The last curriculum stage of training/configs/cpu.yaml (what bench_apex's actors run)."""


def _timed(owner: Any, name: str, totals: Dict[str, float], key: str) -> None:
    """Wrap ``owner.name`` so that its wall time adds up in ``totals[key]``."""
    inner = getattr(owner, name)

    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        try:
            return inner(*args, **kwargs)
        finally:
            totals[key] += time.perf_counter() - start

    setattr(owner, name, wrapper)


def bench_env_step(steps: int = 3000) -> Dict[str, float]:
    """Random actions in one in-process env; steps/s and the parts' shares of the time."""
    from training.envs import InProcessNavEnv, NavEnvConfig

    env = InProcessNavEnv(NavEnvConfig(sim=dict(SCENARIO)))
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    for _ in range(200):  # warm up: caches, line tables, the first episodes
        _, _, term, trunc, _ = env.step(int(rng.integers(28)))
        if term or trunc:
            env.reset()
    start = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(int(rng.integers(28)))
        if term or trunc:
            env.reset()
    rate = steps / (time.perf_counter() - start)

    totals = dict.fromkeys(("sim", "costmap", "observation", "reset"), 0.0)
    _timed(env.sim, "step", totals, "sim")
    _timed(env, "_update_costmap", totals, "costmap")
    _timed(env.builder, "build", totals, "observation")
    _timed(env, "reset", totals, "reset")
    start = time.perf_counter()
    resets = 0
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(int(rng.integers(28)))
        if term or trunc:
            env.reset()
            resets += 1
    wall = time.perf_counter() - start
    # a reset builds its first costmap and observation: those count as the reset's
    out = {"steps_per_s": rate, "episodes_per_1000_steps": 1000.0 * resets / steps}
    for key, seconds in totals.items():
        out[f"{key}_ms_per_step"] = 1e3 * seconds / steps
    out["rest_ms_per_step"] = 1e3 * (wall - sum(totals.values())) / steps
    return out


def bench_vector_policy(seconds: float = 12.0) -> Dict[str, float]:
    """8 envs, the network choosing (one batched forward per vector step), fp32 and bf16
    taking turns in chunks of 8 vector steps; env steps/s and the forward's share."""
    import torch

    from training.collect import Collector
    from training.d3qn import D3QNAgent, D3QNConfig
    from training.envs import make_vec_env

    torch.set_num_threads(1)
    torch.manual_seed(0)
    runs = {}
    for name, bf16 in (("fp32", False), ("bf16", True)):
        env = make_vec_env(8, 0)
        env.set_curriculum(dict(LAST_STAGE))
        collector = Collector(env, np.random.default_rng(0))
        collector.reset(seed=0)
        agent = D3QNAgent(D3QNConfig(bf16=bf16, num_threads=1))
        forward = {"s": 0.0}
        _timed(agent, "q_values", forward, "s")
        collector.collect(agent.q_values, lambda s: 0.1, 4)  # warm up
        forward["s"] = 0.0
        runs[name] = {"collector": collector, "q": agent.q_values, "wall": 0.0, "steps": 0,
                      "forward": forward}  # fmt: skip
    deadline = time.perf_counter() + seconds
    while time.perf_counter() < deadline:
        for run in runs.values():
            start = time.perf_counter()
            run["collector"].collect(run["q"], lambda s: 0.1, 8)
            run["wall"] += time.perf_counter() - start
            run["steps"] += 64
    out: Dict[str, float] = {}
    for name, run in runs.items():
        out[f"{name}_steps_per_s"] = run["steps"] / run["wall"]
        out[f"{name}_forward_ms_per_vector_step"] = 1e3 * run["forward"]["s"] / (run["steps"] / 8)
        out[f"{name}_forward_share"] = run["forward"]["s"] / run["wall"]
    out["bf16_over_fp32"] = out["bf16_steps_per_s"] / out["fp32_steps_per_s"]
    return out


def bench_planner_decision(decisions: int = 300) -> Dict[str, float]:
    """The d3qn planner's decide() with an env step between decisions, fp32 and bf16 on the
    same inputs in turn; p50 of the decision and of its network call, and action agreement."""
    from drl_local_planner.local_planner import make_local_planner
    from training.envs import InProcessNavEnv, NavEnvConfig

    env = InProcessNavEnv(NavEnvConfig(sim=dict(SCENARIO)))
    env.set_curriculum(dict(LAST_STAGE))
    planners = {
        "fp32": make_local_planner("d3qn", num_threads=1),
        "bf16": make_local_planner("d3qn", num_threads=1, bf16=True),
    }
    times: Dict[str, List[float]] = {name: [] for name in planners}
    net_times: Dict[str, List[float]] = {name: [] for name in planners}
    net_totals = {name: {"s": 0.0} for name in planners}
    for name, core in planners.items():
        _timed(core.planner.policy, "q_values", net_totals[name], "s")
    same = 0
    env.reset(seed=0)
    for core in planners.values():
        core.reset(env.task.goal, env.path)
    rng = np.random.default_rng(0)
    for k in range(decisions + 20):
        inputs = env.planner_inputs()
        actions = {}
        order = list(planners.items()) if k % 2 == 0 else list(planners.items())[::-1]
        for name, core in order:
            before = net_totals[name]["s"]
            start = time.perf_counter()
            decision = core.decide(inputs)
            if k >= 20:
                times[name].append(time.perf_counter() - start)
                net_times[name].append(net_totals[name]["s"] - before)
            actions[name] = decision.action
        if k >= 20:
            same += actions["fp32"] == actions["bf16"]
        # the robot follows the fp32 planner, with some random actions to see more states
        action = actions["fp32"] if rng.random() > 0.2 or actions["fp32"] is None else None
        _, _, term, trunc, _ = env.step(int(rng.integers(28)) if action is None else action)
        if term or trunc:
            env.reset()
            for core in planners.values():
                core.reset(env.task.goal, env.path)
    out: Dict[str, float] = {}
    for name in planners:
        out[f"{name}_decide_p50_ms"] = 1e3 * float(np.median(times[name]))
        out[f"{name}_network_p50_ms"] = 1e3 * float(np.median(net_times[name]))
        out[f"{name}_trace"] = str(planners[name].planner.policy.optimized)
    out["bf16_over_fp32_decide"] = out["bf16_decide_p50_ms"] / out["fp32_decide_p50_ms"]
    out["same_action_fraction"] = same / decisions
    return out


def _batch(rng: np.random.Generator, size: int):
    from training.replay import Batch

    def maps():
        return rng.random((size, 3, 60, 60), dtype=np.float32)

    def vector():
        return rng.normal(size=(size, 4)).astype(np.float32)

    return Batch(maps(), vector(), rng.integers(0, 28, size), rng.normal(size=size) * 10,
                 maps(), vector(), rng.random(size) < 0.05, np.zeros(size, bool),
                 np.ones(size, np.float32), np.arange(size))  # fmt: skip


def bench_update(repeats: int = 8, batch: int = 64) -> Dict[str, float]:
    """ms per update of the paper's network: single-tensor Adam (before), multi-tensor Adam
    (now), bf16 autocast + channels_last; at 2 and 1 threads, the variants taking turns."""
    import torch

    from training.d3qn import D3QNAgent, D3QNConfig

    rng = np.random.default_rng(0)
    batches = [_batch(rng, batch) for _ in range(4)]
    out: Dict[str, float] = {}
    for threads in (2, 1):
        torch.set_num_threads(threads)
        agents = {}
        for name in ("loop_adam", "foreach_adam", "bf16"):
            torch.manual_seed(0)
            agent = D3QNAgent(D3QNConfig(batch_size=batch, bf16=name == "bf16"))
            if name == "loop_adam":  # what the agent ran before: torch's CPU default
                agent.optimizer = torch.optim.Adam(
                    agent.online.parameters(), lr=agent.cfg.lr, foreach=False
                )
            agent.update(batches[0])  # warm up (Adam's state, oneDNN's kernels)
            agents[name] = agent
        times: Dict[str, List[float]] = {name: [] for name in agents}
        for k in range(repeats):
            for name, agent in agents.items():
                start = time.perf_counter()
                agent.update(batches[k % len(batches)])
                times[name].append(time.perf_counter() - start)
        for name in agents:
            out[f"{name}_ms_{threads}_threads"] = 1e3 * float(np.median(times[name]))
        base = out[f"loop_adam_ms_{threads}_threads"]
        for name in ("foreach_adam", "bf16"):
            out[f"{name}_speedup_{threads}_threads"] = base / out[f"{name}_ms_{threads}_threads"]
    return out


PARTS: Dict[str, Callable[[], Dict[str, float]]] = {
    "env_step": bench_env_step,
    "vector_policy": bench_vector_policy,
    "planner_decision": bench_planner_decision,
    "update": bench_update,
}
TITLES = {
    "env_step": "in-process env step (12 static + 3 moving), random actions",
    "vector_policy": "8 envs, network choosing, one batched forward per vector step (1 thread)",
    "planner_decision": "d3qn planner decide(), an env step between decisions (1 thread)",
    "update": "update of the paper's network, batch 64",
}


def profile_planner_node(out: Path, seconds: float = 20.0) -> Dict[str, Any]:
    """bench_planner's torch cycle run, planner_node under tools/profiled_node.py."""
    import tempfile

    from tests.benchmarks.bench_planner import bench_planner_cycle
    from tests.rosgraph_harness import RosGraph

    tool = Path(__file__).resolve().parents[2] / "tools" / "profiled_node.py"

    class ProfiledGraph(RosGraph):
        def rosrun(self, package: str, executable: str, *args: str, namespace: str = "",
                   name: str = ""):  # fmt: skip
            if executable != "planner_node":
                return super().rosrun(package, executable, *args, namespace=namespace, name=name)
            env = dict(self.env)
            if namespace:
                env["ROS_NAMESPACE"] = namespace
            command = [sys.executable, str(tool), "--out", str(out), "--", *args]
            return self._spawn(command, "planner_node", env)

    with tempfile.TemporaryDirectory(prefix="bench-") as tmp:
        graph = ProfiledGraph(Path(tmp))
        graph.start_master()
        os.environ.update(ROS_MASTER_URI=graph.uri, ROS_IP="127.0.0.1")
        try:
            import rospy

            rospy.init_node("bench_client", anonymous=True, disable_signals=True)
            cycle = bench_planner_cycle(graph, rospy, "torch", seconds=seconds)
        finally:
            graph.stop_all()
    return {"cycle": cycle, "profile": json.loads(out.read_text())}


def _print(title: str, values: Dict[str, Any]) -> None:
    parts = [f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in values.items()]
    print(f"{title}: " + ", ".join(parts), flush=True)


def cpu_description() -> str:
    """The CPU's model name and which bf16 instructions it has (Linux /proc/cpuinfo)."""
    try:
        with open("/proc/cpuinfo") as stream:
            lines = stream.read().splitlines()
    except OSError:
        return platform.processor() or platform.machine()
    model = next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("model name")), "?")
    flags = next((ln.split(":", 1)[1].split() for ln in lines if ln.startswith("flags")), [])
    bf16 = sorted(f for f in flags if "bf16" in f or f.startswith("amx"))
    return f"{model}, bf16 instructions: {', '.join(bf16) or 'none'}"


def profile_update(batch: int = 64, threads: int = 2, repeats: int = 8) -> Dict[str, Any]:
    """torch.profiler over updates of the paper's network, fp32 and bf16: the ops with the
    most self time, ms per update."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    from training.d3qn import D3QNAgent, D3QNConfig

    torch.set_num_threads(threads)
    rng = np.random.default_rng(0)
    batches = [_batch(rng, batch) for _ in range(2)]
    out: Dict[str, Any] = {}
    for name in ("fp32", "bf16"):
        torch.manual_seed(0)
        agent = D3QNAgent(D3QNConfig(batch_size=batch, bf16=name == "bf16"))
        for k in range(2):
            agent.update(batches[k])
        start = time.perf_counter()
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for k in range(repeats):
                agent.update(batches[k % 2])
        wall = time.perf_counter() - start
        ops = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
        out[name] = {
            "ms_per_update_profiled": 1e3 * wall / repeats,
            "top_self_ms_per_update": {
                e.key: e.self_cpu_time_total / 1e3 / repeats for e in ops[:12]
            },
        }
    return out


def _load() -> List[float]:
    return [round(x, 2) for x in os.getloadavg()]


def run(graph=None, rospy=None) -> Dict[str, Any]:
    """Every part (no ROS graph needed: planner_node's own cycle is in the planner suite)."""
    results: Dict[str, Any] = {"cpu": cpu_description(), "load_average_before": _load()}
    print(f"cpu ceiling: {results['cpu']}")
    print(f"cpu ceiling: load average (1, 5, 15 min) before {results['load_average_before']}")
    for name, part in PARTS.items():
        results[name] = part()
        _print(TITLES[name], results[name])
    results["load_average_after"] = _load()
    print(f"cpu ceiling: load average after {results['load_average_after']}")
    return results


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.benchmarks.bench_cpu")
    parser.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    parser.add_argument("--node-profile", type=Path, metavar="FILE",
                        help="profile planner_node's cycles instead, into FILE")  # fmt: skip
    parser.add_argument("--update-profile", action="store_true",
                        help="profile updates (batch 64, 2 threads) instead")  # fmt: skip
    args = parser.parse_args(argv)
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}; load average {_load()}"
    )
    if args.update_profile:
        found = profile_update()
        print(f"cpu: {cpu_description()}")
        for name, part in found.items():
            ms = part["ms_per_update_profiled"]
            print(f"update ({name}, batch 64, 2 threads), profiled: {ms:.1f} ms per update")
            for op, own in part["top_self_ms_per_update"].items():
                print(f"  {own:7.2f} ms self  {op}")
        if args.json:
            args.json.write_text(json.dumps(found, indent=2))
        return 0
    if args.node_profile:
        found = profile_planner_node(args.node_profile.resolve())
        _print("planner_node cycle through ROS (torch), profiled", found["cycle"])
        profile = found["profile"]
        print(f"profiled: {profile['cycles']} cycles, {profile['wall_ms_per_cycle']:.2f} ms each")
        for row in profile["top"][:20]:
            print(f"  {row['cumulative_ms_per_cycle']:7.3f} ms/cycle cumulative, "
                  f"{row['own_ms_per_cycle']:7.3f} own  {row['function']}")  # fmt: skip
        return 0
    results = run()
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
