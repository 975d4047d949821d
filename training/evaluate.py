"""`python -m training.evaluate [MODEL ...] [--planners d3qn,dwa,vfh,ppo] [--suite FILE] ...`

Scores what the robot runs. Every planner is built by planner_node's own code
(`planner_config.build_planner` over `PlannerNodeConfig`'s defaults): the `LocalPlanner`
wrapped in the safety layer, the node's goal bookkeeping (`controller_patience`,
`goal_timeout`: a goal without progress is *aborted*, as the node aborts it), and replanning
at the node's `planner_frequency`. So a row of this table is a row of the node.
`--no-safety` is a labelled ablation: the planner's own command, unfiltered.

Tasks:
- the generated test sets (`--sets static,moving`; seeds `--seed` .. `--seed + --episodes - 1`):
  `static`: 12 static obstacles, goals 2-6 m away (the paper's count is 10 worlds x 12
  obstacles x 200 tasks; here every task is its own world, so 2000 seeds match it); `moving`:
  the same with 4 people walking among them; `paper`: the paper's Table 2 protocol, 12 static
  obstacles and goals 2-3 m away;
- the world-family sets (box2d_sim.scenario.FAMILIES, goals 2-6 m): `posts` (dense thin posts
  and table legs), `office` (corridors, doors, rooms), `warehouse` (racks, aisles, pallets),
  `traps` (U-traps and narrow passages across the way), each also as `<family>_moving` with
  4 people (people walk through walls and racks: they are targets, not agents).
  **Held out:** `posts` and `office` are never trained on. No training stage, family mix or
  validation set (`eval_sets`) may use them; they are test sets only, like the hand-made
  `training/suites/cafeteria.yaml` and `office.yaml`. `clutter` (the `static` and `moving`
  sets), `warehouse` and `traps` are the training families;
- or a task suite (`--suite FILE`, YAML, see `load_suite`): fixed worlds with a fixed start and
  goal, e.g. `training/suites/*.yaml`; generated sets can be written as suites too.

Test seeds: TEST_SEED (1,000,000) on. They are never used for training, validation or model
selection: validation uses the trainer's `eval_seed` (50,000 on) and training draws its worlds
from seeds 0.. . The old range 100,000+ fed a selection decision and is retired.

Per task: outcome (arrived / collision / timeout / aborted), steps, sim time, path length,
mean |delta w| per step, safety stops (cycles whose command the safety layer zeroed), the
return, and, with a suite's `ref_length`, the time-normalised score
`success * OT / clip(T, 2 OT, 8 OT)`, OT = ref_length / 2.0 m/s. Then one row per planner and
set: E_r (mean return), success, reach steps, |dw|, collision, timeout and abort rates.
`--json OUT` writes the rows, every task's record, the command and the git commit.

Transports (`--transport`): `inprocess` (default) steps the simulator and costmap cores in
this process; `ros` drives the same tasks through the ROS graph (a lock-step sim_node and a
costmap_node per world, on `--master-uri` or a private master). Same seeds, same outcomes.
Needs the catkin workspace sourced for `ros` (`source catkin_ws/devel/setup.bash`).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np
import yaml

from drl_local_planner.local_planner import PLANNERS, LocalPlanner, SafeLocalPlanner
from drl_local_planner.planner import GoalStatus, ReplanSchedule
from drl_local_planner.planner_config import (
    PlannerNodeConfig,
    build_planner,
    goal_monitor,
    recovery_config,
)
from drl_local_planner.recovery import GoalRecovery
from drl_local_planner.safety import SafetyError
from training.envs import InProcessNavEnv, NavEnvBase, NavEnvConfig

TRANSPORTS = ("inprocess", "ros")
OUTCOMES = ("arrived", "collision", "timeout", "aborted")
TEST_SEED = 1_000_000
"""First test seed: never used for training, validation or selection (see the docstring)."""
HELD_OUT_FAMILIES = ("posts", "office")
"""World families never used for training, validation or selection (see the docstring)."""
STALL_WINDOW = 50
"""Cycles at the end of a failed task over which a stall is measured."""
STALL_DISTANCE = 0.1
"""[m] A failed task whose robot moved less than this over STALL_WINDOW cycles stalled."""
REFERENCE_SPEED = 2.0
"""m/s in the time-normalised score's OT = ref_length / REFERENCE_SPEED (BARN's constant)."""

TEST_SETS = {
    "static": {
        "num_static_obstacles": 12,
        "num_moving_obstacles": 0,
        "min_goal_distance": 2.0,
        "max_goal_distance": 6.0,
    },
    "moving": {
        "num_static_obstacles": 12,
        "num_moving_obstacles": 4,
        "min_goal_distance": 2.0,
        "max_goal_distance": 6.0,
    },
    # The paper's Table 2 protocol: 12 obstacles, goals 2-3 m away (the paper's local goals
    # lie 2-3 m along the global path; here the straight-line distance, as the generator
    # draws it).
    "paper": {
        "num_static_obstacles": 12,
        "num_moving_obstacles": 0,
        "min_goal_distance": 2.0,
        "max_goal_distance": 3.0,
    },
    # One set per world family, without and with people; posts and office are held out of
    # training (module docstring).
    **{
        f"{family}{suffix}": {
            "family": family,
            "num_moving_obstacles": people,
            "min_goal_distance": 2.0,
            "max_goal_distance": 6.0,
        }
        for family in ("posts", "office", "warehouse", "traps")
        for suffix, people in (("", 0), ("_moving", 4))
    },
}


class SuiteError(ValueError):
    """A task suite file is malformed; the message names the file, the task and the key."""


# --------------------------------------------------------------------------- tasks


@dataclass
class Task:
    """One navigation task: a seeded world, and where the robot starts and must go."""

    seed: int
    """Seeds the world (generated layout, people, sensor noise)."""
    start: Optional[Tuple[float, float, float]] = None
    """(x, y, yaw) in the world frame; None: the generator's (or the world file's) choice."""
    goal: Optional[Tuple[float, float]] = None
    max_steps: Optional[int] = None
    """Step limit of this task; None: the env's (300)."""
    ref_length: Optional[float] = None
    """Reference path length [m] for the time-normalised score."""
    name: str = ""


@dataclass
class TaskSet:
    """Tasks that share one world source (so one env, one sim_node, serves them all)."""

    name: str
    sim: Dict[str, Any]
    """SimulationConfig fields of the env (generator settings or a world file)."""
    tasks: List[Task]


def generated_set(name: str, first_seed: int, count: int) -> TaskSet:
    """A generated test set (TEST_SETS) as tasks, seeds first_seed .. first_seed + count - 1."""
    if name not in TEST_SETS:
        raise ValueError(f"unknown test set {name!r}; known: {sorted(TEST_SETS)}")
    tasks = [Task(seed=s, name=f"{name}#{s}") for s in range(first_seed, first_seed + count)]
    return TaskSet(name, {"generate": True, **TEST_SETS[name]}, tasks)


def load_suite(path: os.PathLike) -> List[TaskSet]:
    """The task sets of a suite YAML, one per world file (in order of first appearance)::

        name: office                         # optional, default the file name
        tasks:
          - world: worlds/office.world.yaml  # relative to the suite file
            start: [1.0, 1.0, 0.0]           # x, y, yaw in the world frame
            goal: [8.0, 6.5]
            max_steps: 500                   # optional, default the env's (300)
            ref_length: 11.4                 # optional: reference path length [m]
            seed: 0                          # optional: people and noise (default 0)
          - generate: static                 # a generated test set as suite entries
            seeds: [1000000, 200]            # first seed, count

    SuiteError names the file, the task index and the key of anything malformed.
    """
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise SuiteError(f"{path}: cannot read the suite: {exc}") from None
    if not isinstance(data, dict) or not isinstance(data.get("tasks"), list) or not data["tasks"]:
        raise SuiteError(f"{path}: a suite is a mapping with a non-empty list `tasks`")
    unknown = sorted(set(data) - {"name", "tasks"})
    if unknown:
        raise SuiteError(f"{path}: unknown key(s) {unknown} (name, tasks)")
    suite = str(data.get("name") or path.stem)
    sets: Dict[str, TaskSet] = {}
    for i, entry in enumerate(data["tasks"]):
        where = f"{path}: tasks[{i}]"
        if not isinstance(entry, dict):
            raise SuiteError(f"{where}: must be a mapping, got {entry!r}")
        if "generate" in entry:
            _take(entry, where, {"generate", "seeds"}, {"generate", "seeds"})
            seeds = entry["seeds"]
            if not (isinstance(seeds, list) and len(seeds) == 2 and all(_is_int(s) for s in seeds)):
                raise SuiteError(f"{where}.seeds: must be [first, count], got {seeds!r}")
            try:
                generated = generated_set(str(entry["generate"]), seeds[0], seeds[1])
            except ValueError as exc:
                raise SuiteError(f"{where}.generate: {exc}") from None
            key = f"{suite}/{generated.name}"
            sets.setdefault(key, TaskSet(key, generated.sim, [])).tasks.extend(generated.tasks)
            continue
        _take(
            entry,
            where,
            {"world", "start", "goal"},
            {"world", "start", "goal", "max_steps", "ref_length", "seed", "name"},
        )
        world = (path.parent / str(entry["world"])).resolve()
        if not world.is_file():
            raise SuiteError(f"{where}.world: no such file {world}")
        task = Task(
            seed=_int(entry.get("seed", 0), f"{where}.seed", minimum=0),
            start=tuple(_numbers(entry["start"], 3, f"{where}.start")),
            goal=tuple(_numbers(entry["goal"], 2, f"{where}.goal")),
            max_steps=None
            if entry.get("max_steps") is None
            else _int(entry["max_steps"], f"{where}.max_steps", minimum=1),
            ref_length=None
            if entry.get("ref_length") is None
            else _positive(entry["ref_length"], f"{where}.ref_length"),
            name=str(entry.get("name") or f"{world.stem}#{i}"),
        )
        key = f"{suite}/{world.name.split('.')[0]}"
        sim = {"generate": False, "world_file": str(world)}
        sets.setdefault(key, TaskSet(key, sim, [])).tasks.append(task)
    return list(sets.values())


def _take(entry: Dict, where: str, required: set, allowed: set) -> None:
    missing = sorted(required - set(entry))
    if missing:
        raise SuiteError(f"{where}: missing key(s) {missing}")
    unknown = sorted(set(entry) - allowed)
    if unknown:
        raise SuiteError(f"{where}: unknown key(s) {unknown} (allowed: {sorted(allowed)})")


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _int(value: Any, where: str, minimum: int) -> int:
    if not _is_int(value) or value < minimum:
        raise SuiteError(f"{where}: must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _positive(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise SuiteError(f"{where}: must be a number > 0, got {value!r}")
    return float(value)


def _numbers(value: Any, count: int, where: str) -> List[float]:
    ok = isinstance(value, list) and len(value) == count
    ok = ok and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
    if not ok or not all(math.isfinite(v) for v in value):
        raise SuiteError(f"{where}: must be a list of {count} finite numbers, got {value!r}")
    return [float(v) for v in value]


# --------------------------------------------------------------------------- one task


def time_normalised_score(success: bool, sim_time: float, ref_length: Optional[float]):
    """success * OT / clip(T, 2 OT, 8 OT), OT = ref_length / REFERENCE_SPEED; None without a
    reference length."""
    if ref_length is None:
        return None
    optimal = ref_length / REFERENCE_SPEED
    return float(success) * optimal / float(np.clip(sim_time, 2 * optimal, 8 * optimal))


def run_task(
    env: NavEnvBase,
    planner: SafeLocalPlanner,
    task: Task,
    node: Optional[PlannerNodeConfig] = None,
    safety: bool = True,
    snap_to_actions: bool = False,
    record: Optional[Any] = None,
    trace: Optional[List[Tuple[float, float, float]]] = None,
) -> Dict[str, Any]:
    """One task through the deployed decision path; the per-task record.

    Each cycle, as planner_node's: the goal monitor (patience, time limit) gated by the
    node's recovery behaviours (a stall or an oscillation runs clear_costmap, rotate,
    back_off in turn before the goal is aborted), the running behaviour's command or the
    planner's decision (safety-filtered unless ``safety`` is False), the command for one
    control period, then a replan when due. Not mirrored: ``~yaw_goal_tolerance`` (the
    node's default, pi, accepts any heading) and planning from the nearest free cell when
    the start touches an obstacle (the env falls back to a straight plan).

    For demonstrations (``training.demonstrations``): ``snap_to_actions`` executes the
    nearest action of the env's action table instead of the command (so the states are those
    a discrete policy meets), and ``record(obs, action, reward, next_obs, terminated,
    truncated)`` receives every transition of the env's own observations. ``trace`` gets
    the robot's pose (x, y, yaw) at the start and after every control period (figures).
    """
    node = node or PlannerNodeConfig()
    options = {"task": {"start": task.start, "goal": task.goal, "max_steps": task.max_steps}}
    obs, info = env.reset(seed=task.seed, options=options)
    goal = tuple(info["goal"])
    planner.reset(goal, env.path)
    inputs = env.planner_inputs()
    monitor = goal_monitor(node, goal, inputs.now)
    recovery = GoalRecovery(recovery_config(node), 1.0 / node.controller_frequency)
    replan = ReplanSchedule(node.planner_frequency, inputs.now)
    recoveries: List[str] = []
    start_time = inputs.now
    total, ws, stops, length = 0.0, [], 0, 0.0
    fallbacks = 0  # cycles that sent a safe-action fallback (Decision.fallback_from)
    outcome, stationary_collision, reason = "", False, ""
    pose = np.asarray(inputs.robot_pose[:2], dtype=np.float64)
    recent = collections.deque([pose], maxlen=STALL_WINDOW + 1)  # poses of the last cycles
    if trace is not None:
        trace.append(tuple(float(x) for x in inputs.robot_pose))
    while True:
        xy, yaw = inputs.robot_pose[:2], inputs.robot_pose[2]
        status = recovery.gate(monitor.update(inputs.now, xy, yaw), monitor, inputs.now, xy)
        if recovery.started:
            recoveries.append(recovery.started)
        if status == GoalStatus.ABORTED:
            outcome, reason = "aborted", monitor.reason
            break
        if status == GoalStatus.SUCCEEDED:
            outcome, reason = "arrived", monitor.reason
            break
        if recovery.active:
            step, reasons = recovery.cycle(
                planner.safety, inputs.costmap_view(), inputs.now, inputs.stamps, monitor
            )
            if step.clear_costmap:
                env.clear_costmap()
            stops += int(bool(reasons))
            v, w = step.command
        else:
            if safety:
                decision = planner.decide(inputs)
            else:
                decision = planner.planner.decide(inputs)
                if decision.reasons:
                    decision.command = (0.0, 0.0)
            stops += int(decision.stopped_by_safety)
            fallbacks += int(decision.fallback_from is not None)
            recovery.note_command(decision.command)
            v, w = decision.command
        speed = abs(float(inputs.velocity[0]))
        if snap_to_actions:
            action = env.actions.nearest(v, w)
            v, w = env.actions.command(action)
            next_obs, reward, terminated, truncated, info = env.step(action)
            if record is not None:
                record(obs, action, reward, next_obs, terminated, truncated)
            obs = next_obs
        else:
            _, reward, terminated, truncated, info = env.step_velocity(v, w, observe=False)
        total += reward
        ws.append(w)
        inputs = env.planner_inputs()
        new_pose = np.asarray(inputs.robot_pose[:2], dtype=np.float64)
        length += float(np.hypot(*(new_pose - pose)))
        pose = new_pose
        recent.append(pose)
        if trace is not None:
            trace.append(tuple(float(x) for x in inputs.robot_pose))
        if terminated or truncated:
            outcome = "collision" if info["collision"] else "arrived" if info["arrived"] else ""
            outcome = outcome or "timeout"
            stationary_collision = bool(info["collision"] and speed < 0.05)
            reason = ", ".join(info.get("hit", [])) if info["collision"] else ""
            break
        if replan.due(inputs.now):
            env.replan()
    sim_time = inputs.now - start_time
    moved_at_end = float(np.hypot(*(recent[-1] - recent[0])))
    stalled = outcome in ("timeout", "aborted") and moved_at_end < STALL_DISTANCE
    return {
        "task": task.name,
        "seed": task.seed,
        "outcome": outcome,
        "success": outcome == "arrived",
        "collision": outcome == "collision",
        "timeout": outcome == "timeout",
        "aborted": outcome == "aborted",
        "stalled": stalled,
        "stationary_collision": stationary_collision,
        "steps": len(ws),
        "sim_time": round(sim_time, 6),
        "path_length": length,
        "return": total,
        "mean_abs_delta_w": mean_abs_delta_w(ws),
        "safety_stops": stops,
        "safe_action_fallbacks": fallbacks,
        "recoveries": recoveries,
        "score": time_normalised_score(outcome == "arrived", sim_time, task.ref_length),
        "reason": reason,
    }


def mean_abs_delta_w(ws: Sequence[float]) -> float:
    """Mean |w_t - w_(t-1)| over an episode's commands, starting from rest (the paper's)."""
    if not len(ws):
        return 0.0
    return float(np.mean(np.abs(np.diff(np.concatenate([[0.0], ws])))))


# --------------------------------------------------------------------------- table


@dataclass
class Metrics:
    method: str
    test_set: str
    episodes: int
    expected_return: float
    success_rate: float
    reach_steps: float
    mean_abs_delta_w: float
    collision_rate: float
    timeout_rate: float
    aborted_rate: float = 0.0
    stationary_collision_rate: float = 0.0
    """Collisions in which the robot stood still (|v| < 0.05 m/s): a person walked into it."""
    safety_stops: float = 0.0
    """Mean zeroed cycles per task."""
    stall_rate: float = 0.0
    """Tasks ended without arriving (timeout, aborted) in which the robot moved less than
    STALL_DISTANCE over its last STALL_WINDOW cycles."""
    score: Optional[float] = None
    """Mean time-normalised score, over the tasks that have a reference length."""
    noise_std: float = 0.0
    transport: str = "inprocess"
    safety: bool = True


def summarize(
    method: str,
    test_set: str,
    records: Sequence[Dict[str, Any]],
    noise_std: float = 0.0,
    transport: str = "inprocess",
    safety: bool = True,
) -> Metrics:
    """Pure: per-task records -> the table row."""
    if not records:
        raise ValueError("no episodes to summarize")

    def rate(key: str) -> float:
        return float(np.mean([bool(r[key]) for r in records]))

    success = np.array([r["success"] for r in records], dtype=bool)
    steps = np.array([r["steps"] for r in records], dtype=np.float64)
    scores = [r["score"] for r in records if r.get("score") is not None]
    return Metrics(
        method=method,
        test_set=test_set,
        episodes=len(records),
        expected_return=float(np.mean([r["return"] for r in records])),
        success_rate=float(success.mean()),
        reach_steps=float(steps[success].mean()) if success.any() else float("nan"),
        mean_abs_delta_w=float(np.mean([r["mean_abs_delta_w"] for r in records])),
        collision_rate=rate("collision"),
        timeout_rate=rate("timeout"),
        aborted_rate=rate("aborted") if all("aborted" in r for r in records) else 0.0,
        stationary_collision_rate=rate("stationary_collision")
        if all("stationary_collision" in r for r in records)
        else 0.0,
        safety_stops=float(np.mean([r.get("safety_stops", 0) for r in records])),
        stall_rate=rate("stalled") if all("stalled" in r for r in records) else 0.0,
        score=float(np.mean(scores)) if scores else None,
        noise_std=noise_std,
        transport=transport,
        safety=safety,
    )


HEADER = (
    f"{'method':<18}{'set':<16}{'noise':>6}{'N':>6}{'E_r':>9}{'success':>9}"
    f"{'reach':>7}{'|dw|':>7}{'coll':>7}{'still':>7}{'t/out':>7}{'abort':>7}{'stall':>7}"
    f"{'stops':>7}{'score':>7}"
)

_TRANSPORT_TITLES = {
    "inprocess": "in-process env (training.envs.InProcessNavEnv)",
    "ros": "ROS graph (training.ros_env.RosBridgeNavEnv: lock-step sim_node + costmap_node)",
}


def format_title(transport: str, safety: bool = True) -> str:
    """The line above the table naming the transport and the decision path of the rows."""
    path = (
        "planner + safety layer + goal monitor + replanning, as planner_node runs it"
        if safety
        else "ABLATION --no-safety: the planner's own command, no safety layer"
    )
    return f"transport: {transport} - {_TRANSPORT_TITLES[transport]}\ndecision path: {path}"


def format_row(m: Metrics) -> str:
    score = "-" if m.score is None else f"{m.score:.3f}"
    return (
        f"{m.method + ' ':<18}{m.test_set + ' ':<16}{m.noise_std:>6.2f}{m.episodes:>6d}"
        f"{m.expected_return:>9.1f}{m.success_rate:>9.3f}{m.reach_steps:>7.1f}"
        f"{m.mean_abs_delta_w:>7.3f}{m.collision_rate:>7.3f}{m.stationary_collision_rate:>7.3f}"
        f"{m.timeout_rate:>7.3f}{m.aborted_rate:>7.3f}{m.stall_rate:>7.3f}{m.safety_stops:>7.1f}"
        f"{score:>7}"
    )


def json_row(m: Metrics) -> Dict:
    """A row for --json: NaN (reach steps of a method that never arrived) becomes null."""
    return {
        k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in asdict(m).items()
    }


def format_task_table(records: Sequence[Dict[str, Any]]) -> str:
    """One line per task (suites): outcome, steps, time, length, |dw|, stops, score."""
    lines = [
        f"{'task':<28}{'outcome':<11}{'steps':>6}{'time':>8}{'length':>8}"
        f"{'|dw|':>7}{'stops':>6}{'score':>7}"
    ]
    for r in records:
        score = "-" if r.get("score") is None else f"{r['score']:.3f}"
        lines.append(
            f"{r['task'][:27]:<28}{r['outcome']:<11}{r['steps']:>6d}{r['sim_time']:>8.1f}"
            f"{r['path_length']:>8.2f}{r['mean_abs_delta_w']:>7.3f}{r['safety_stops']:>6d}"
            f"{score:>7}"
        )
    return "\n".join(lines)


# --------------------------------------------------------------------------- evaluation


def make_env(
    task_set: TaskSet,
    noise_std: float = 0.0,
    env_overrides: Optional[Dict] = None,
    transport: str = "inprocess",
    namespace: str = "/eval",
    log_dir: Optional[Path] = None,
) -> NavEnvBase:
    """The env of a task set. `transport="ros"` starts its sim_node + costmap_node in
    `namespace` on the current master (see `training.ros_env.ros_master`); close() stops them."""
    if transport not in TRANSPORTS:
        raise ValueError(f"unknown transport {transport!r}; known: {', '.join(TRANSPORTS)}")
    overrides = dict(env_overrides or {})
    sim = {**dict(overrides.pop("sim", None) or {}), **task_set.sim}
    if noise_std > 0:
        sim["lidar_noise_std"] = noise_std
    cfg = NavEnvConfig.from_dict({**overrides, "sim": sim})
    if transport == "inprocess":
        return InProcessNavEnv(cfg)
    from training.ros_env import RosBridgeNavEnv

    return RosBridgeNavEnv(namespace, cfg, start_world=True, log_dir=log_dir)


@contextlib.contextmanager
def _transport_context(
    transport: str, master_uri: Optional[str], log_dir: Optional[Path], progress: bool
) -> Iterator[None]:
    if transport != "ros":
        yield
        return
    from training.ros_env import ros_master

    with ros_master(master_uri, log_dir) as uri:
        if progress:
            print(f"ROS master: {uri}{' (given)' if master_uri else ' (private)'}", flush=True)
        yield


def evaluate(
    planners: Dict[str, LocalPlanner],
    task_sets: Sequence[TaskSet],
    noise_levels: Sequence[float] = (0.0,),
    progress: bool = True,
    transport: str = "inprocess",
    master_uri: Optional[str] = None,
    log_dir: Optional[Path] = None,
    records: Optional[Dict[Tuple[str, str, float], List[Dict[str, Any]]]] = None,
    safety: bool = True,
    env_overrides: Optional[Dict[str, Any]] = None,
) -> List[Metrics]:
    """Every planner on the same tasks of every task set and noise level.

    `planners`: name -> a safety-wrapped planner (`planner_config.build_planner`). `records`,
    if given, receives the per-task records of each row under (name, set, noise), in task
    order. `transport="ros"`: through the ROS graph, on the master at `master_uri` or on a
    private one; each (set, noise) gets its own nodes, stopped when done, on errors and on
    Ctrl-C.
    """
    from tqdm import tqdm

    if transport not in TRANSPORTS:
        raise ValueError(f"unknown transport {transport!r}; known: {', '.join(TRANSPORTS)}")
    rows = []
    with _transport_context(transport, master_uri, log_dir, progress):
        for k, task_set in enumerate(task_sets):
            for i, noise in enumerate(noise_levels):
                # A namespace of its own per world, so that a given master may hold others.
                namespace = f"/eval_{os.getpid()}_{k}_{i}"
                env = make_env(task_set, noise, env_overrides, transport, namespace, log_dir)
                try:
                    for name, planner in planners.items():
                        tasks = tqdm(task_set.tasks, disable=not progress, leave=False)
                        task_records = [run_task(env, planner, t, safety=safety) for t in tasks]
                        if records is not None:
                            records[(name, task_set.name, noise)] = task_records
                        row = summarize(name, task_set.name, task_records, noise, transport, safety)
                        rows.append(row)
                        if progress:
                            print(format_row(row), flush=True)
                finally:
                    env.close()
    return rows


class _BatchedQ:
    """``q_values(Observation)`` over a batch Q function ``(maps[B], vector[B]) -> (B, A)``."""

    def __init__(self, batch_q) -> None:
        self.batch_q = batch_q

    def q_values(self, observation) -> np.ndarray:
        return np.asarray(self.batch_q(observation.maps[None], observation.vector[None]))[0]


def network_planner(batch_q, obs_cfg=None, node: Optional[PlannerNodeConfig] = None):
    """A network being trained as the node would deploy it: D3QN planner + the node's safety
    layer. ``batch_q(maps, vector) -> (B, n_actions)`` (the trainer's ``agent.q_values``)."""
    from drl_local_planner.actions import ActionTable
    from drl_local_planner.d3qn_planner import D3QNPlanner
    from drl_local_planner.planner_config import safety_config
    from drl_local_planner.safety import SafetyLayer

    node = node or PlannerNodeConfig()
    planner = D3QNPlanner(
        _BatchedQ(batch_q), ActionTable(), obs_cfg, turn_hysteresis=node.turn_hysteresis
    )
    return SafeLocalPlanner(
        planner, SafetyLayer(safety_config(node)), safe_action_fallback=node.safe_action_fallback
    )


# --------------------------------------------------------------------------- plots


def plot_noise(rows: List[Metrics], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines = sorted({(r.method, r.test_set) for r in rows})
    one_set = len({test_set for _, test_set in lines}) == 1
    fig, ax = plt.subplots(figsize=(8, 4))
    for method, test_set in lines:
        pts = sorted(
            (r.noise_std, r.success_rate)
            for r in rows
            if r.method == method and r.test_set == test_set
        )
        ax.plot(*zip(*pts), marker="o", label=method if one_set else f"{method} ({test_set})")
    ax.set_xlabel("laser noise std [m]")
    ax.set_ylabel("reach rate")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    # Beside the axes, not over them: the lines of a sweep often cross in the middle.
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    only = f", {lines[0][1]} set" if one_set and lines else ""
    ax.set_title(f"Reach rate against laser noise{only}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# --------------------------------------------------------------------------- command line


def model_names(models: List[str], names: Optional[str], others: List[str]):
    """The table names of the MODELs, or a string that says what is wrong with --names."""
    if names is None:
        return ["d3qn"] if len(models) == 1 else [f"d3qn_{i + 1}" for i in range(len(models))]
    given = [n.strip() for n in names.split(",")]
    if len(given) != len(models):
        return f"--names gives {len(given)} name(s) for {len(models)} MODEL(s)"
    if any(not n or any(c.isspace() for c in n) for n in given):
        return f"--names: every name must be non-empty and without spaces, got {names!r}"
    clash = sorted({n for n in given if given.count(n) > 1 or n in others})
    if clash:
        return (
            f"--names: {', '.join(clash)} used twice "
            "(names must differ from each other and from the other planners)"
        )
    return given


def _ros_problem() -> Optional[str]:
    """Why the ROS transport cannot start here, or None."""
    hint = "source catkin_ws/devel/setup.bash (after `make setup`)"
    for tool in ("rosmaster", "rosrun", "rospack"):
        if shutil.which(tool) is None:
            return f"{tool} not found: {hint}"
    for package in ("box2d_sim", "drl_local_planner"):
        found = subprocess.run(
            ["rospack", "find", package], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        if found.returncode != 0:
            return f"ROS package {package} not found: {hint}"
    return None


def git_commit() -> Dict[str, Any]:
    """The commit of the code that produced a record, and whether the tree was dirty."""
    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit, "dirty": bool(dirty)}


class _Terminated(BaseException):
    """SIGTERM / SIGHUP, raised in the main thread so that cleanup runs as for Ctrl-C.

    A BaseException, like KeyboardInterrupt: rospy turns an Exception raised inside a
    service call into a ServiceException, which would hide the signal."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


@contextlib.contextmanager
def _terminate_as_exception() -> Iterator[None]:
    def raise_terminated(signum, _frame):
        raise _Terminated(signum)

    signals = [signal.SIGTERM] + ([signal.SIGHUP] if hasattr(signal, "SIGHUP") else [])
    previous = {sig: signal.signal(sig, raise_terminated) for sig in signals}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def build_planners(
    models: List[str], names: List[str], kinds: List[str], ppo_model: Optional[str], backend: str
) -> Dict[str, LocalPlanner]:
    """name -> the planner planner_node would run for it (PlannerNodeConfig defaults)."""
    planners: Dict[str, LocalPlanner] = {}
    for kind in kinds:
        if kind == "d3qn" and models:
            for name, model in zip(names, models):
                planners[name] = build_planner(
                    PlannerNodeConfig(planner="d3qn", model=model, backend=backend)
                )
            continue
        model = ppo_model if kind == "ppo" else ""
        planners[kind] = build_planner(
            PlannerNodeConfig(planner=kind, model=model or "", backend=backend)
        )
    return planners


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m training.evaluate",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "models",
        nargs="*",
        metavar="MODEL",
        help="D3QN checkpoint(s) for the d3qn rows (default: the shipped model)",
    )
    parser.add_argument(
        "--planners",
        default=",".join(PLANNERS),
        help=f"comma list of {', '.join(PLANNERS)} (default: all)",
    )
    parser.add_argument(
        "--names",
        help="comma list of table names for the MODELs (default: d3qn for one model; "
        "d3qn_1, d3qn_2, ... for several)",
    )
    parser.add_argument("--suite", type=Path, help="task suite YAML (instead of --sets)")
    parser.add_argument("--episodes", type=int, default=200, help="tasks per generated set")
    parser.add_argument(
        "--seed",
        type=int,
        default=TEST_SEED,
        help=f"first test seed (default {TEST_SEED}: never used for training or selection)",
    )
    parser.add_argument("--sets", default="static,moving")
    parser.add_argument("--ppo-model", help="PPO checkpoint (default: the shipped one)")
    parser.add_argument("--noise", default="0", help="comma list of laser noise std [m]")
    parser.add_argument("--backend", default="torch", choices=["torch", "numpy"])
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (default 1: with other work on the cores a second thread made "
        "each forward pass 10-20x slower)",
    )
    parser.add_argument(
        "--no-safety",
        action="store_true",
        help="ABLATION: score the planners' own commands, without the safety layer",
    )
    parser.add_argument(
        "--visible-local-goal",
        action="store_true",
        help="ABLATION: the D3QN's local goal is the last point of the plan it can see "
        "(ObservationConfig.visible_local_goal), whatever its checkpoint was trained with",
    )
    parser.add_argument(
        "--turn-hysteresis",
        type=float,
        default=None,
        metavar="Q",
        help="ABLATION: the D3QN keeps the last turn rate among actions within Q of the best "
        "(planner_node's ~turn_hysteresis, default "
        f"{PlannerNodeConfig().turn_hysteresis:g}; 0 = plain argmax)",
    )
    parser.add_argument(
        "--safe-action-fallback",
        choices=("on", "off"),
        default=None,
        help="the D3QN sends its best action the stop zone allows when the stop zone blocks "
        "its choice (planner_node's ~safe_action_fallback, default "
        f"{'on' if PlannerNodeConfig().safe_action_fallback else 'off'})",
    )
    parser.add_argument(
        "--stop-zone-decel",
        type=float,
        default=None,
        metavar="A",
        help="ABLATION: the stop zone keeps room to brake at A m/s^2 (planner_node's "
        f"~stop_zone_decel, default {PlannerNodeConfig().stop_zone_decel:g}; 0 = one period)",
    )
    parser.add_argument(
        "--transport",
        default="inprocess",
        choices=TRANSPORTS,
        help="inprocess: the cores in this process (default); ros: through the ROS graph",
    )
    parser.add_argument(
        "--master-uri",
        help="with --transport ros: use this running ROS master (default: a private one)",
    )
    parser.add_argument("--tasks", action="store_true", help="print one line per task")
    parser.add_argument("--json", type=Path, help="write rows + every task's record as JSON")
    parser.add_argument("--png", type=Path, help="noise-sweep plot (with several --noise)")
    args = parser.parse_args(argv)

    kinds = [k for k in args.planners.split(",") if k]
    unknown = sorted(set(kinds) - set(PLANNERS))
    if unknown or not kinds:
        parser.error(f"--planners: unknown {unknown}; known: {', '.join(PLANNERS)}")
    if args.models and "d3qn" not in kinds:
        parser.error("MODEL given but d3qn is not in --planners")
    names = model_names(args.models, args.names, [k for k in kinds if k != "d3qn"])
    if isinstance(names, str):
        parser.error(names)
    for model in args.models:
        if not Path(model).is_file():
            parser.error(f"model file not found: {model}")
    if args.ppo_model and "ppo" not in kinds:
        parser.error("--ppo-model given but ppo is not in --planners")
    if args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    if args.master_uri and args.transport != "ros":
        parser.error("--master-uri is for --transport ros")
    if args.transport == "ros":
        problem = _ros_problem()
        if problem:
            parser.error(f"--transport ros: {problem}")
    if args.suite is not None:
        try:
            task_sets = load_suite(args.suite)
        except SuiteError as exc:
            parser.error(str(exc))
    else:
        sets = [s for s in args.sets.split(",") if s]
        unknown = sorted(set(sets) - set(TEST_SETS))
        if unknown:
            parser.error(f"unknown test set(s) {unknown}; known: {sorted(TEST_SETS)}")
        task_sets = [generated_set(s, args.seed, args.episodes) for s in sets]
    if "d3qn" in kinds or "ppo" in kinds:
        import torch

        torch.set_num_threads(args.threads)
    try:
        planners = build_planners(args.models, names, kinds, args.ppo_model, args.backend)
    except ValueError as exc:
        parser.error(str(exc))
    if args.turn_hysteresis is not None and not args.turn_hysteresis >= 0:
        parser.error("--turn-hysteresis must be >= 0")
    if args.visible_local_goal or args.turn_hysteresis is not None or args.safe_action_fallback:
        from drl_local_planner.d3qn_planner import D3QNPlanner

        for planner in planners.values():
            if not isinstance(planner.planner, D3QNPlanner):
                continue
            if args.visible_local_goal:
                planner.planner.change_observation(visible_local_goal=True)
            if args.turn_hysteresis is not None:
                planner.planner.turn_hysteresis = args.turn_hysteresis
            if args.safe_action_fallback:
                planner.safe_action_fallback = args.safe_action_fallback == "on"
    if args.stop_zone_decel is not None:
        for planner in planners.values():
            try:  # SafetyConfig checks the value as the node's parameters are checked
                cfg = replace(planner.safety.cfg, stop_zone_decel=args.stop_zone_decel)
            except SafetyError as exc:
                parser.error(f"--stop-zone-decel: {exc}")
            planner.safety.retune(cfg)
    noise = [float(x) for x in args.noise.split(",")]
    safety = not args.no_safety
    code = git_commit()  # at the start: the code that ran, whatever changes during the run
    print(format_title(args.transport, safety))
    print(HEADER)
    records: Dict[Tuple[str, str, float], List[Dict[str, Any]]] = {}
    try:
        with _terminate_as_exception():
            rows = evaluate(
                planners,
                task_sets,
                noise,
                transport=args.transport,
                master_uri=args.master_uri,
                records=records,
                safety=safety,
            )
    except (KeyboardInterrupt, _Terminated) as exc:
        # evaluate() has stopped every node and the master it started on its way out.
        what = "Ctrl-C" if isinstance(exc, KeyboardInterrupt) else str(exc)
        print(f"evaluate: interrupted ({what}); nothing left running", file=sys.stderr)
        signum = signal.SIGINT if isinstance(exc, KeyboardInterrupt) else exc.signum
        return 128 + int(signum)
    if args.tasks:
        for (name, set_name, level), task_records in records.items():
            print(f"\n{name} on {set_name} (noise {level:g})")
            print(format_task_table(task_records))
    print("\n" + format_title(args.transport, safety))
    print(HEADER)
    for row in rows:
        print(format_row(row))
    if args.json:
        payload = {
            "command": ["python", "-m", "training.evaluate", *(argv or sys.argv[1:])],
            "code": code,
            "rows": [json_row(r) for r in rows],
            "tasks": [
                {"method": name, "set": set_name, "noise_std": level, **record}
                for (name, set_name, level), task_records in records.items()
                for record in task_records
            ],
        }
        args.json.write_text(json.dumps(payload, indent=1, allow_nan=False))
    if args.png:
        plot_noise(rows, args.png)
    return 0


if __name__ == "__main__":
    sys.exit(main())
