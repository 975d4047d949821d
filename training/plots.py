"""`python -m training.plots RUN_DIR [--out PNG]`: the training indicator curves (paper Fig. 4).

Reads the run's `progress.csv` (written by the trainer) and draws, against env steps:
success / collision / timeout rates over the last episodes, mean episode return, mean
episode length, and the curriculum stage.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np


def read_progress(path: Path) -> Dict[str, np.ndarray]:
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    if not rows:
        raise ValueError(f"{path}: no rows yet")
    return {key: np.array([float(r[key]) for r in rows]) for key in rows[0]}


def plot_training(progress: Dict[str, np.ndarray], out: Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = progress["step"] / 1000.0
    fig, axes = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    ax = axes[0]
    ax.plot(steps, progress["success_rate"], label="success", color="tab:green")
    ax.plot(steps, progress["collision_rate"], label="collision", color="tab:red")
    ax.plot(steps, progress["timeout_rate"], label="timeout", color="tab:orange")
    ax.set_ylabel("rate (last episodes)")
    ax.set_ylim(0, 1.02)
    ax.legend(loc="upper left")
    stage_ax = ax.twinx()
    stage_ax.step(steps, progress["stage"] + 1, where="post", color="grey", alpha=0.5)
    stage_ax.set_ylabel("curriculum stage", color="grey")
    axes[1].plot(steps, progress["mean_return"], color="tab:blue")
    axes[1].set_ylabel("mean return")
    axes[2].plot(steps, progress["mean_length"], color="tab:purple")
    axes[2].set_ylabel("mean episode steps")
    axes[2].set_xlabel("env steps [k]")
    for axis in axes:
        axis.grid(alpha=0.3)
    fig.suptitle(title or "training indicators")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.plots", description=__doc__)
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--out", type=Path, help="PNG path (default RUN_DIR/training.png)")
    args = parser.parse_args(argv)
    csv_path = args.run_dir / "progress.csv"
    if not csv_path.is_file():
        parser.error(f"{csv_path} not found: is {args.run_dir} a training run folder?")
    out = args.out or args.run_dir / "training.png"
    plot_training(read_progress(csv_path), out, title=str(args.run_dir))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
