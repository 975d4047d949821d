"""Command line: ``python -m training train CONFIG [--resume] [--total-steps N]``, and
``python -m training ppo CONFIG [--total-steps N]`` (the PPO baseline, training.ppo).

Subcommands are argparse subparsers; add one with a ``_add_<name>(subparsers)`` function
that sets ``func`` and list it in ``_COMMANDS``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from typing import Callable, List, Optional


def _run_train(args: argparse.Namespace) -> int:
    from training.trainer import TrainConfig, train

    cfg = TrainConfig.from_yaml(args.config)
    if args.run_dir is not None:
        cfg.run_dir = args.run_dir
    if args.num_threads is not None:
        cfg.d3qn = dataclasses.replace(cfg.d3qn, num_threads=args.num_threads)  # re-validated
    # the record gets the command as typed, not this file's path
    command = ["python", "-m", "training", *args.argv]
    result = train(cfg, resume=args.resume, total_steps=args.total_steps, command=command)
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
