"""Command line: ``python -m training train CONFIG [--resume] [--total-steps N] [--set KEY=VALUE]
[--time-limit S] [--ray-address ADDRESS]``, and ``python -m training ppo CONFIG [--total-steps
N]`` (the PPO baseline, training.ppo). A training config with a ``ray:`` block trains on Ray
(training.apex).

Subcommands are argparse subparsers; add one with a ``_add_<name>(subparsers)`` function
that sets ``func`` and list it in ``_COMMANDS``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from typing import Any, Callable, Dict, List, Optional, Sequence


def _load_train_config(path: str, overrides: Sequence[str]) -> Any:
    """TrainConfig from the YAML file with ``KEY=VALUE`` overrides (dotted keys, YAML values)
    applied first, so they are checked like the file's own keys."""
    import yaml

    from training.trainer import TrainConfig, TrainConfigError

    if not overrides:
        return TrainConfig.from_yaml(path)
    with open(path, encoding="utf-8") as f:
        data = yaml.safe_load(f) or {}
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise TrainConfigError(f"--set {item!r}: expected KEY=VALUE (e.g. ray.num_actors=2)")
        *parents, last = key.split(".")
        node: Dict[str, Any] = data
        for part in parents:
            if node.get(part) is None:
                node[part] = {}
            node = node[part]
            if not isinstance(node, dict):
                raise TrainConfigError(f"--set {key}: {part} is not a mapping")
        node[last] = yaml.safe_load(value)
    try:
        return TrainConfig.from_dict(data)
    except ValueError as exc:
        raise TrainConfigError(f"{path} with --set: {exc}") from None


def _run_train(args: argparse.Namespace) -> int:
    from training.trainer import TrainConfigError, train

    cfg = _load_train_config(args.config, args.set)
    if args.run_dir is not None:
        cfg.run_dir = args.run_dir
    if args.ray_address is not None:
        if cfg.ray is None:
            raise TrainConfigError("--ray-address needs a ray: block in the config")
        cfg.ray.address = args.ray_address
    if args.num_threads is not None:
        cfg.d3qn = dataclasses.replace(cfg.d3qn, num_threads=args.num_threads)  # re-validated
    # the record gets the command as typed, not this file's path
    command = ["python", "-m", "training", *args.argv]
    result = train(cfg, resume=args.resume, total_steps=args.total_steps, command=command,
                   time_limit=args.time_limit)  # fmt: skip
    print(
        f"done: {result.step} steps, {result.updates} updates, {result.episodes} episodes, "
        f"stage {result.stage}; run folder {cfg.run_dir}"
    )
    return 0


def _add_train(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("train", help="train the D3QN planner (training/configs/*.yaml)")
    p.add_argument("config", help="training config YAML (TrainConfig)")
    p.add_argument("--resume", action="store_true", help="go on from the run's last checkpoint")
    p.add_argument("--total-steps", type=int, default=None, help="override total_steps")
    p.add_argument("--run-dir", default=None, help="override run_dir")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key (dotted, YAML value; repeatable), e.g. ray.num_actors=2",
    )
    p.add_argument(
        "--time-limit",
        type=float,
        default=None,
        metavar="SECONDS",
        help="stop after this long in the training loop, checkpointed (resume goes on)",
    )
    p.add_argument(
        "--ray-address",
        default=None,
        help="Ray cluster to train on (auto, ray://HOST:PORT): overrides ray.address",
    )
    p.add_argument(
        "--num-threads",
        type=int,
        default=None,
        help="override d3qn.num_threads (may differ on --resume): 1 when other jobs share the "
        "cores, where a second torch thread waiting on a busy core slows updates down",
    )
    p.set_defaults(func=_run_train)


def _run_ppo(args: argparse.Namespace) -> int:
    from training.ppo import PPOConfig, train_ppo

    cfg = PPOConfig.from_yaml(args.config)
    if args.run_dir is not None:
        cfg.run_dir = args.run_dir
    result = train_ppo(cfg, total_steps=args.total_steps, progress=True)
    print(
        f"done: {result.step} steps, {result.updates} updates, {result.episodes} episodes; "
        f"checkpoint {result.checkpoint}"
    )
    return 0


def _add_ppo(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("ppo", help="train the PPO scan baseline (training/configs/ppo.yaml)")
    p.add_argument("config", help="PPO config YAML (training.ppo.PPOConfig)")
    p.add_argument("--total-steps", type=int, default=None, help="override total_steps")
    p.add_argument("--run-dir", default=None, help="override run_dir")
    p.set_defaults(func=_run_ppo)


_COMMANDS: List[Callable[[argparse._SubParsersAction], None]] = [_add_train, _add_ppo]


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training", description=__doc__)
    subparsers = parser.add_subparsers(dest="command", required=True)
    for add in _COMMANDS:
        add(subparsers)
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    args.argv = argv
    from box2d_sim.config import ConfigError
    from training.d3qn import D3QNConfigError
    from training.ppo import PPOConfigError
    from training.trainer import TrainConfigError

    # ConfigError: every block read by the typed loader (env, curriculum, ...).
    errors = (TrainConfigError, D3QNConfigError, ConfigError, PPOConfigError)
    try:
        return int(args.func(args))
    except errors as exc:  # one line, no traceback
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
