"""Does ``d3qn: {bf16: true}`` learn as fp32 does? The tiny learning run of
tests/test_training_real_env.py (24k env steps on stage-one worlds, the pooled network), with
and without bf16, same seed; greedy success on the test's 40 fixed tasks before and after.

    python -m tests.benchmarks.bench_bf16_learning [--seeds 0 1] [--json FILE]

Not part of ``make bench`` (about 80 s of one free core per run); printed, never asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Optional


def one_run(seed: int, bf16: bool) -> Dict[str, Any]:
    import torch

    from tests.test_training_real_env import LEARNING_RUN, PooledDuelingQ, greedy_success
    from training.d3qn import D3QNAgent
    from training.trainer import TrainConfig, train

    torch.set_num_threads(1)
    raw = {**LEARNING_RUN, "seed": seed, "d3qn": {**LEARNING_RUN["d3qn"], "bf16": bf16}}
    with tempfile.TemporaryDirectory() as tmp:
        cfg = TrainConfig.from_dict({**raw, "run_dir": str(Path(tmp) / "run")})
        torch.manual_seed(cfg.seed)  # as the trainer does: this is the run's initial network
        untrained = greedy_success(D3QNAgent(cfg.d3qn, PooledDuelingQ))
        start = time.perf_counter()
        result = train(cfg, network_factory=PooledDuelingQ, progress=False)
        wall = time.perf_counter() - start
        trained = greedy_success(result.agent)
    return {
        "seed": seed,
        "bf16": bf16,
        "untrained_success": untrained,
        "trained_success": trained,
        "updates": result.updates,
        "train_wall_s": wall,
    }


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.benchmarks.bench_bf16_learning")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--json", type=Path, help="also write the results to this JSON file")
    args = parser.parse_args(argv)
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}; load average before "
        f"{[round(x, 2) for x in os.getloadavg()]}",
        flush=True,
    )
    rows = []
    for seed in args.seeds:
        for bf16 in (False, True):
            row = one_run(seed, bf16)
            rows.append(row)
            print(
                f"seed {seed}, {'bf16' if bf16 else 'fp32'}: greedy success on 40 tasks "
                f"{row['untrained_success']:.3f} -> {row['trained_success']:.3f}, "
                f"{row['updates']} updates, {row['train_wall_s']:.0f} s",
                flush=True,
            )
    print(f"load average after {[round(x, 2) for x in os.getloadavg()]}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
