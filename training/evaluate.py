"""`python -m training.evaluate MODEL [--episodes N] [--seed S] ...`: the paper's test protocol.

Test sets (seeded, the same for every method):
- `static`: 12 static obstacles, goals 2-6 m away (the paper: 10 worlds x 12 obstacles x
  200 tasks; here every task is its own generated world, seeds S .. S+N-1, so N = 2000
  matches the paper's count);
- `moving`: the same with 4 people walking among the obstacles.

Methods: each MODEL (greedy D3QN, any checkpoint; several at once with `--names a,b` to name
their rows, e.g. a model trained with noise beside one trained without), `vfh` and `dwa`
(training.baselines), `ppo` (greedy PPO scan policy, training.ppo; `--baselines ...,ppo
--ppo-model PATH`).
Metrics (the paper's four, plus two): E_r (mean episode return), success rate, reach steps
(mean steps of successful episodes), mean |delta w| per step (rad/s), collision rate,
timeout rate. `--noise 0,0.1,0.2,0.3` adds the laser-noise sweep (Fig. 6) and a PNG.

Transports (`--transport`): `inprocess` (default) steps the simulator and costmap cores in
this process (training.envs.InProcessNavEnv); `ros` runs every method through the ROS graph
(training.ros_env.RosBridgeNavEnv: a lock-step sim_node and a costmap_node per test set,
started here, on the master given by `--master-uri` or on a private rosmaster started and
stopped here). Same seeds, same tasks; every node stops on exit and on Ctrl-C. Needs the
catkin workspace sourced (`source catkin_ws/devel/setup.bash`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Dict, Iterator, List, Optional, Tuple

import numpy as np

from training.baselines import DWAPlanner, VFHPlanner
from training.envs import InProcessNavEnv, NavEnvBase, NavEnvConfig

TRANSPORTS = ("inprocess", "ros")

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
}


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
    noise_std: float = 0.0
    transport: str = "inprocess"


def summarize(
    method: str,
    test_set: str,
    episodes: List[Dict[str, float]],
    noise_std: float = 0.0,
    transport: str = "inprocess",
) -> Metrics:
    """Pure: per-episode records -> the table row."""
    if not episodes:
        raise ValueError("no episodes to summarize")
    returns = np.array([e["return"] for e in episodes])
    success = np.array([e["success"] for e in episodes], dtype=bool)
    steps = np.array([e["steps"] for e in episodes])
    dw = np.array([e["mean_abs_delta_w"] for e in episodes])
    return Metrics(
        method=method,
        test_set=test_set,
        episodes=len(episodes),
        expected_return=float(returns.mean()),
        success_rate=float(success.mean()),
        reach_steps=float(steps[success].mean()) if success.any() else float("nan"),
        mean_abs_delta_w=float(dw.mean()),
        collision_rate=float(np.mean([e["collision"] for e in episodes])),
        timeout_rate=float(np.mean([e["timeout"] for e in episodes])),
        noise_std=noise_std,
        transport=transport,
    )


def mean_abs_delta_w(ws: List[float]) -> float:
    """Mean |w_t - w_(t-1)| over an episode's commands, starting from rest."""
    if not ws:
        return 0.0
    return float(np.mean(np.abs(np.diff(np.concatenate([[0.0], ws])))))


def run_episodes(
    env: NavEnvBase, act: Callable, seeds: List[int], progress: bool = False
) -> List[Dict[str, float]]:
    """`act(env, obs) -> ("action", index) | ("velocity", (v, w))` for each step."""
    from tqdm import tqdm

    records = []
    for seed in tqdm(seeds, disable=not progress, leave=False):
        obs, _ = env.reset(seed=seed)
        total, ws = 0.0, []
        while True:
            kind, value = act(env, obs)
            if kind == "action":
                v, w = env.actions.command(int(value))
                obs, reward, term, trunc, info = env.step(int(value))
            else:
                v, w = value
                obs, reward, term, trunc, info = env.step_velocity(v, w)
            total += reward
            ws.append(w)
            if term or trunc:
                break
        records.append(
            {
                "return": total,
                "success": info["arrived"],
                "steps": len(ws),
                "collision": info["collision"],
                "timeout": info["timeout"],
                "mean_abs_delta_w": mean_abs_delta_w(ws),
                "seed": seed,
            }
        )
    return records


def model_actor(model_path: str, backend: str = "torch") -> Callable:
    from drl_local_planner.observation import Observation
    from drl_local_planner.qnetwork import QPolicy

    policy, _, _, _ = QPolicy.from_checkpoint(model_path, backend=backend)

    def act(env, obs):
        q = policy.q_values(Observation(maps=obs["maps"], vector=obs["vector"]))
        return "action", int(np.argmax(q))

    return act


def baseline_actor(planner) -> Callable:
    def act(env, obs):
        return "velocity", planner.act(env)

    return act


def make_env(
    test_set: str,
    noise_std: float,
    env_overrides: Optional[Dict] = None,
    transport: str = "inprocess",
    namespace: str = "/eval",
    log_dir: Optional[Path] = None,
):
    """The test set's env. `transport="ros"` starts its sim_node + costmap_node in `namespace`
    on the current master (see `training.ros_env.ros_master`); close() stops them."""
    sim = {"generate": True, **TEST_SETS[test_set]}
    if noise_std > 0:
        sim["lidar_noise_std"] = noise_std
    cfg = NavEnvConfig.from_dict({**(env_overrides or {}), "sim": sim})
    if transport == "inprocess":
        return InProcessNavEnv(cfg)
    if transport == "ros":
        from training.ros_env import RosBridgeNavEnv

        return RosBridgeNavEnv(namespace, cfg, start_world=True, log_dir=log_dir)
    raise ValueError(f"unknown transport {transport!r}; known: {', '.join(TRANSPORTS)}")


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
    methods: Dict[str, Callable],
    test_sets: List[str],
    episodes: int,
    seed: int,
    noise_levels: List[float],
    progress: bool = True,
    transport: str = "inprocess",
    master_uri: Optional[str] = None,
    log_dir: Optional[Path] = None,
    records: Optional[Dict[Tuple[str, str, float], List[Dict[str, float]]]] = None,
) -> List[Metrics]:
    """Every method on the same seeded tasks of every test set and noise level.

    `transport="ros"`: through the ROS graph, on the master at `master_uri` or on a private
    one started and stopped here; each (test set, noise) gets its own sim_node and
    costmap_node, stopped when it is done, on errors and on Ctrl-C. `records`, if given,
    receives each row's per-episode records under (method, test set, noise), in seed order,
    for paired per-task comparisons.
    """
    if transport not in TRANSPORTS:
        raise ValueError(f"unknown transport {transport!r}; known: {', '.join(TRANSPORTS)}")
    rows = []
    seeds = list(range(seed, seed + episodes))
    with _transport_context(transport, master_uri, log_dir, progress):
        for test_set in test_sets:
            for i, noise in enumerate(noise_levels):
                # A namespace of its own per world, so that a given master may hold others.
                namespace = f"/eval_{os.getpid()}_{test_set}_{i}"
                env = make_env(test_set, noise, None, transport, namespace, log_dir)
                try:
                    for name, act in methods.items():
                        episode_records = run_episodes(env, act, seeds, progress)
                        if records is not None:
                            records[(name, test_set, noise)] = episode_records
                        rows.append(summarize(name, test_set, episode_records, noise, transport))
                        if progress:
                            print(format_row(rows[-1]), flush=True)
                finally:
                    env.close()
    return rows


HEADER = (
    f"{'method':<18}{'set':<8}{'noise':>6}{'N':>6}{'E_r':>9}{'success':>9}"
    f"{'reach':>7}{'|dw|':>7}{'coll':>7}{'t/out':>7}"
)

_TRANSPORT_TITLES = {
    "inprocess": "in-process env (training.envs.InProcessNavEnv)",
    "ros": "ROS graph (training.ros_env.RosBridgeNavEnv: lock-step sim_node + costmap_node)",
}


def format_title(transport: str) -> str:
    """The line above the table naming the transport the rows were measured through."""
    return f"transport: {transport} - {_TRANSPORT_TITLES[transport]}"


def format_row(m: Metrics) -> str:
    return (
        f"{m.method + ' ':<18}{m.test_set:<8}{m.noise_std:>6.2f}{m.episodes:>6d}"
        f"{m.expected_return:>9.1f}{m.success_rate:>9.3f}{m.reach_steps:>7.1f}"
        f"{m.mean_abs_delta_w:>7.3f}{m.collision_rate:>7.3f}{m.timeout_rate:>7.3f}"
    )


def json_row(m: Metrics) -> Dict:
    """A row for --json: a metric without episodes to average (reach steps of a method that
    never arrived) is null, not the NaN that strict JSON readers refuse."""
    return {
        k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in asdict(m).items()
    }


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


def model_names(models: List[str], names: Optional[str], baselines: List[str]):
    """The table names of the MODELs, or a string that says what is wrong with --names."""
    if names is None:
        return ["d3qn"] if len(models) == 1 else [f"d3qn_{i + 1}" for i in range(len(models))]
    given = [n.strip() for n in names.split(",")]
    if len(given) != len(models):
        return f"--names gives {len(given)} name(s) for {len(models)} MODEL(s)"
    if any(not n or any(c.isspace() for c in n) for n in given):
        return f"--names: every name must be non-empty and without spaces, got {names!r}"
    clash = sorted({n for n in given if given.count(n) > 1 or n in baselines})
    if clash:
        return (
            f"--names: {', '.join(clash)} used twice "
            "(names must differ from each other and from the baselines)"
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
        help="D3QN checkpoint(s) to evaluate on the same tasks (omit: baselines only)",
    )
    parser.add_argument(
        "--names",
        help="comma list of table names for the MODELs (default: d3qn for one model; "
        "d3qn_1, d3qn_2, ... for several)",
    )
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument(
        "--seed", type=int, default=100_000, help="first test seed (kept apart from training seeds)"
    )
    parser.add_argument("--sets", default="static,moving")
    parser.add_argument(
        "--baselines", default="vfh,dwa", help="comma list of vfh, dwa, ppo; or 'none'"
    )
    parser.add_argument("--ppo-model", help="PPO checkpoint (training.ppo) for the ppo baseline")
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
        "--transport",
        default="inprocess",
        choices=TRANSPORTS,
        help="inprocess: the cores in this process (default); ros: through the ROS graph",
    )
    parser.add_argument(
        "--master-uri",
        help="with --transport ros: use this running ROS master (default: a private one)",
    )
    parser.add_argument("--json", type=Path, help="write the table as JSON")
    parser.add_argument("--png", type=Path, help="noise-sweep plot (with several --noise)")
    args = parser.parse_args(argv)
    sets = [s for s in args.sets.split(",") if s]
    unknown = sorted(set(sets) - set(TEST_SETS))
    if unknown:
        parser.error(f"unknown test set(s) {unknown}; known: {sorted(TEST_SETS)}")
    if args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    baselines = [b for b in args.baselines.split(",") if b and b != "none"]
    methods: Dict[str, Callable] = {}
    names = model_names(args.models, args.names, baselines)
    if isinstance(names, str):
        parser.error(names)
    if args.models or "ppo" in baselines:
        import torch

        torch.set_num_threads(args.threads)
    for name, model in zip(names, args.models):
        if not Path(model).is_file():
            parser.error(f"model file not found: {model}")
        methods[name] = model_actor(model, args.backend)
    if args.ppo_model and "ppo" not in baselines:
        parser.error("--ppo-model given but ppo is not in --baselines")
    if args.master_uri and args.transport != "ros":
        parser.error("--master-uri is for --transport ros")
    if args.transport == "ros":
        problem = _ros_problem()
        if problem:
            parser.error(f"--transport ros: {problem}")
    for name in baselines:
        if name not in ("vfh", "dwa", "ppo"):
            parser.error(f"unknown baseline {name!r} (vfh, dwa, ppo)")
        if name == "ppo":
            if not args.ppo_model or not Path(args.ppo_model).is_file():
                parser.error(f"the ppo baseline needs --ppo-model FILE (got {args.ppo_model!r})")
            from training.ppo import PPOPolicy

            methods[name] = PPOPolicy.load(args.ppo_model).act
        else:
            methods[name] = baseline_actor(VFHPlanner() if name == "vfh" else DWAPlanner())
    if not methods:
        parser.error("nothing to evaluate: give a MODEL or baselines")
    noise = [float(x) for x in args.noise.split(",")]
    print(format_title(args.transport))
    print(HEADER)
    try:
        with _terminate_as_exception():
            rows = evaluate(
                methods,
                sets,
                args.episodes,
                args.seed,
                noise,
                transport=args.transport,
                master_uri=args.master_uri,
            )
    except (KeyboardInterrupt, _Terminated) as exc:
        # evaluate() has stopped every node and the master it started on its way out.
        what = "Ctrl-C" if isinstance(exc, KeyboardInterrupt) else str(exc)
        print(f"evaluate: interrupted ({what}); nothing left running", file=sys.stderr)
        signum = signal.SIGINT if isinstance(exc, KeyboardInterrupt) else exc.signum
        return 128 + int(signum)
    print("\n" + format_title(args.transport))
    print(HEADER)
    for row in rows:
        print(format_row(row))
    if args.json:
        args.json.write_text(json.dumps([json_row(r) for r in rows], indent=2, allow_nan=False))
    if args.png:
        plot_noise(rows, args.png)
    return 0


if __name__ == "__main__":
    sys.exit(main())
