"""Demonstrations from a classical planner, and DQfD-style pretraining of the D3QN on them.

    python -m training.demonstrations collect --episodes 2000 --out demos.npz
    python -m training.demonstrations train demos.npz --run-dir output/dqfd --updates 20000

Why: the D3QN loses to DWA (README, Evaluation), and a behaviour clone of DWA into the very
same network, observation and action table reached DWA's level in minutes (FINDINGS.md). The
gap is in how the D3QN is trained, not in its design. DQfD (Hester et al. 2018) learns from
demonstrations with the TD loss *and* a large-margin loss that makes the expert's action
the greedy one by a margin, so the Q values stay usable for self-play afterwards.

- **Collect** (:func:`collect`): the expert (default DWA, built by planner_node's own code)
  drives through the deployed decision path (``training.evaluate.run_task``: safety layer,
  goal monitor, replanning) with its command snapped to the nearest of the 28 actions and
  that action executed, so the states are those a discrete policy meets. Every transition of
  the env's own observations goes into a ``PrioritizedReplay`` (uint8 frames, stacks rebuilt
  by index), saved as one ``.npz``.
- **Train** (:func:`train`): minibatches from the demo replay; loss = double-DQN Huber TD
  + ``margin_weight`` * large-margin loss (:func:`large_margin_loss`); Adam, target sync,
  optional bf16 autocast (this CPU has AMX). Every ``eval_every`` updates the network runs
  as the node would run it (``training.evaluate.network_planner``) on validation seeds
  (50,000+, never the test seeds); the best is exported as ``model_best.pt``.
- Training tasks: the last curriculum stage of ``cpu.yaml`` (12 static + 3 moving obstacles,
  goals 2-6 m) by default; families held out of training (``posts``, ``office``) are refused.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
import torch
from torch import nn

from training.evaluate import HELD_OUT_FAMILIES
from training.replay import PrioritizedReplay

__all__ = ["DemoConfig", "collect", "large_margin_loss", "main", "train"]

LAST_STAGE = {
    "num_static_obstacles": 12,
    "num_moving_obstacles": 3,
    "min_goal_distance": 2.0,
    "max_goal_distance": 6.0,
}


def large_margin_loss(q: torch.Tensor, expert: torch.Tensor, margin: float) -> torch.Tensor:
    """DQfD's J_E per sample: max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E), l = margin for a != a_E.

    Zero exactly when the expert's action beats every other by at least ``margin``.
    """
    penalty = torch.full_like(q, float(margin))
    penalty.scatter_(1, expert[:, None], 0.0)
    return (q + penalty).max(dim=1).values - q.gather(1, expert[:, None]).squeeze(1)


# --------------------------------------------------------------------------- collect


def _check_training_scenario(scenario: Dict[str, Any]) -> None:
    family = scenario.get("family")
    if family in HELD_OUT_FAMILIES:
        raise ValueError(f"family {family!r} is held out of training; test on it instead")


def collect(
    episodes: int,
    seed: int = 0,
    expert: str = "dwa",
    scenario: Any = None,
    capacity: Optional[int] = None,
    progress: bool = True,
) -> Dict[str, Any]:
    """Drive ``episodes`` generated tasks (seeds ``seed``..) with the expert; returns
    {"replay": PrioritizedReplay, "records": per-task records (run_task's)}.

    ``scenario``: generator settings, or a list of them taken in turn (a family mix)."""
    from tqdm import tqdm

    from drl_local_planner.planner_config import PlannerNodeConfig, build_planner
    from training.evaluate import Task, TaskSet, make_env, run_task

    scenarios = scenario if isinstance(scenario, list) else [scenario or LAST_STAGE]
    for item in scenarios:
        _check_training_scenario(item)
    envs = [make_env(TaskSet("demos", {"generate": True, **item}, [])) for item in scenarios]
    env = envs[0]
    planner = build_planner(PlannerNodeConfig(planner=expert))
    # The expert's episodes average ~50 steps (at most max_steps + 1 frames): 120 frames per
    # episode keeps them all in practice; a longer run overwrites the oldest, as a replay does.
    capacity = capacity or episodes * 120
    replay = PrioritizedReplay(capacity, num_envs=1, seed=seed)

    def record(obs, action, reward, next_obs, terminated, truncated):
        replay.add(0, obs, action, reward, next_obs, terminated, truncated)

    records = []
    try:
        for k in tqdm(range(episodes), disable=not progress, desc="demos"):
            task = Task(seed=seed + k, name=f"demo#{seed + k}")
            env = envs[k % len(envs)]
            record_k = run_task(env, planner, task, snap_to_actions=True, record=record)
            records.append({**record_k, "scenario": scenarios[k % len(scenarios)]})
            # A goal the monitor aborted leaves its episode open: the next one starts fresh.
            replay.end_episodes()
    finally:
        for env in envs:
            env.close()
    return {"replay": replay, "records": records}


# --------------------------------------------------------------------------- train


@dataclass
class DemoConfig:
    """Pretraining on demonstrations (``train``)."""

    run_dir: str = "output/dqfd"
    updates: int = 20_000
    batch_size: int = 64
    lr: float = 2.5e-4
    gamma: float = 0.99
    margin: float = 10.0
    """DQfD's l(a_E, a) for a != a_E, in Q units. DQfD's 0.8 was for rewards clipped to +-1;
    here a step costs 5 and arrival pays 500, so the margin is two steps' cost."""
    margin_weight: float = 1.0
    td_weight: float = 1.0
    weight_decay: float = 1e-5
    target_sync_every: int = 1000
    grad_clip: float = 10.0
    huber_delta: float = 1.0
    bf16: bool = True
    """bf16 autocast with channels_last (CPUs with AMX: about 2x per update)."""
    eval_every: int = 2000
    eval_episodes: int = 50
    eval_seed: int = 50_000
    eval_sets: List[str] = field(default_factory=lambda: ["static", "moving"])
    seed: int = 0
    num_threads: int = 1


def _update(online, target, optimizer, batch, cfg: DemoConfig) -> Dict[str, float]:
    from training.d3qn import batch_tensors, double_dqn_target

    t = batch_tensors(batch)
    maps, vector, actions = t["maps"], t["vector"], t["actions"]
    next_maps, next_vector = t["next_maps"], t["next_vector"]
    rewards, terminated = t["rewards"], t["terminated"]
    if cfg.bf16:
        maps = maps.contiguous(memory_format=torch.channels_last)
        next_maps = next_maps.contiguous(memory_format=torch.channels_last)
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16)
    with torch.no_grad(), autocast:
        both = online(torch.cat([maps, next_maps]), torch.cat([vector, next_vector])).float()
        next_online = both[len(actions) :]
        next_target = target(next_maps, next_vector).float()
        td_target = double_dqn_target(rewards, terminated, next_online, next_target, cfg.gamma)
    with autocast:
        q_all = online(maps, vector).float()
    q = q_all.gather(1, actions[:, None]).squeeze(1)
    td = nn.functional.huber_loss(q, td_target, reduction="mean", delta=cfg.huber_delta)
    margin = large_margin_loss(q_all, actions, cfg.margin).mean()
    loss = cfg.td_weight * td + cfg.margin_weight * margin
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if cfg.grad_clip > 0:
        nn.utils.clip_grad_norm_(online.parameters(), cfg.grad_clip)
    optimizer.step()
    agree = float((q_all.argmax(dim=1) == actions).float().mean())
    return {
        "loss": float(loss.detach()),
        "td": float(td.detach()),
        "margin": float(margin.detach()),
        "agree": agree,
    }


def _validate(online, cfg: DemoConfig) -> Dict[str, float]:
    from training.evaluate import evaluate, generated_set, network_planner

    def batch_q(maps, vector):
        with torch.no_grad():
            return online(torch.as_tensor(maps), torch.as_tensor(vector)).float().numpy()

    online.eval()
    try:
        task_sets = [generated_set(n, cfg.eval_seed, cfg.eval_episodes) for n in cfg.eval_sets]
        rows = evaluate({"d3qn": network_planner(batch_q)}, task_sets, progress=False)
    finally:
        online.train()
    return {row.test_set: row.success_rate for row in rows}


def train(replay: PrioritizedReplay, cfg: DemoConfig, command: Optional[List[str]] = None):
    """Pretrain a fresh DuelingQNetwork on the demo replay; writes to ``cfg.run_dir``:
    ``progress.csv``, ``eval.csv``, ``model_best.pt`` (best validation) and ``model_last.pt``."""
    from drl_local_planner.actions import ActionTable
    from drl_local_planner.checkpoint import save_checkpoint
    from drl_local_planner.observation import ObservationConfig
    from training.d3qn import default_network
    from training.evaluate import git_commit

    torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)
    run = Path(cfg.run_dir)
    run.mkdir(parents=True, exist_ok=True)
    online, target = default_network(), default_network()
    target.load_state_dict(online.state_dict())
    target.requires_grad_(False)
    if cfg.bf16:
        online = online.to(memory_format=torch.channels_last)
        target = target.to(memory_format=torch.channels_last)
    optimizer = torch.optim.Adam(online.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    meta = {
        "trained": True,
        "command": " ".join(command or sys.argv),
        "code": git_commit(),
        "demo_config": asdict(cfg),
        "demo_transitions": len(replay),
    }
    (run / "record.json").write_text(json.dumps(meta, indent=1))
    best, started, stats = -math.inf, time.perf_counter(), []
    progress_path, eval_path = run / "progress.csv", run / "eval.csv"
    with open(progress_path, "w", newline="") as f:
        csv.writer(f).writerow(["update", "loss", "td", "margin", "agree", "updates_per_s"])
    with open(eval_path, "w", newline="") as f:
        csv.writer(f).writerow(["update", *[f"success_{n}" for n in cfg.eval_sets], "mean"])
    for k in range(1, cfg.updates + 1):
        batch = replay.sample(cfg.batch_size, beta=0.0)  # uniform-weighted: all are expert
        stats.append(_update(online, target, optimizer, batch, cfg))
        if k % cfg.target_sync_every == 0:
            target.load_state_dict(online.state_dict())
        if k % 200 == 0:
            mean = {key: float(np.mean([s[key] for s in stats])) for key in stats[0]}
            rate = k / (time.perf_counter() - started)
            with open(progress_path, "a", newline="") as f:
                csv.writer(f).writerow([k, *(round(mean[c], 5) for c in mean), round(rate, 3)])
            stats = []
        if cfg.eval_every and (k % cfg.eval_every == 0 or k == cfg.updates):
            rates = _validate(online, cfg)
            score = float(np.mean(list(rates.values())))
            with open(eval_path, "a", newline="") as f:
                csv.writer(f).writerow([k, *rates.values(), score])
            print(f"update {k}: validation {rates}", flush=True)
            export = online.to(memory_format=torch.contiguous_format)
            if score > best + 1e-9:
                best = score
                save_checkpoint(
                    run / "model_best.pt",
                    export,
                    ObservationConfig(),
                    ActionTable(),
                    {**meta, "update": k, "validation_success": rates},
                )
            if cfg.bf16:
                online.to(memory_format=torch.channels_last)
    save_checkpoint(
        run / "model_last.pt",
        online.to(memory_format=torch.contiguous_format),
        ObservationConfig(),
        ActionTable(),
        {**meta, "update": cfg.updates},
    )
    return online


# --------------------------------------------------------------------------- CLI


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m training.demonstrations",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    c = sub.add_parser("collect", help="drive the expert, write a demo replay .npz")
    c.add_argument("--episodes", type=int, default=2000)
    c.add_argument("--seed", type=int, default=0, help="first training seed (not a test seed)")
    c.add_argument("--expert", default="dwa", choices=["dwa", "vfh", "ppo"])
    c.add_argument(
        "--scenario",
        default="{}",
        help="JSON generator settings over the last stage's, or a JSON list of them (a mix)",
    )
    c.add_argument("--out", type=Path, required=True)
    t = sub.add_parser("train", help="DQfD pretraining on a demo replay")
    t.add_argument("demos", type=Path)
    for f_name, f_value in asdict(DemoConfig()).items():
        if isinstance(f_value, list):
            continue
        flag = "--" + f_name.replace("_", "-")
        if isinstance(f_value, bool):
            t.add_argument(flag, type=lambda s: s.lower() in ("1", "true", "yes"), default=f_value)
        else:
            t.add_argument(flag, type=type(f_value), default=f_value)
    args = parser.parse_args(argv)
    if args.command == "collect":
        given = json.loads(args.scenario)
        items = given if isinstance(given, list) else [given]
        scenario = [{**LAST_STAGE, **item} for item in items]
        try:
            out = collect(args.episodes, args.seed, args.expert, scenario)
        except ValueError as exc:
            parser.error(str(exc))
        out["replay"].save(args.out)
        records = out["records"]
        summary = {o: sum(r["outcome"] == o for r in records) for o in ("arrived", "collision")}
        print(f"{len(out['replay'])} transitions from {len(records)} tasks: {summary}")
        with open(args.out.with_suffix(".records.json"), "w") as f:
            command = ["python", "-m", "training.demonstrations", *(argv or sys.argv[1:])]
            json.dump({"command": command, "scenario": scenario, "records": records}, f)
        return 0
    if not args.demos.is_file():
        parser.error(f"no such demo file: {args.demos}")
    cfg = DemoConfig(**{k: getattr(args, k) for k in asdict(DemoConfig()) if hasattr(args, k)})
    with np.load(args.demos, allow_pickle=False) as data:
        capacity = int(data["frames"].shape[0])
    replay = PrioritizedReplay(capacity, num_envs=1)
    replay.load(args.demos)
    train(replay, cfg, command=["python", "-m", "training.demonstrations", *(argv or sys.argv[1:])])
    return 0


if __name__ == "__main__":
    sys.exit(main())
