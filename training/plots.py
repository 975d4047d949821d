"""`python -m training.plots RUN_DIR [--out PNG]`: the training indicator curves (paper Fig. 4).

Reads the run's `progress.csv` (written by the trainer) and draws, against env steps:
success / collision / timeout rates over the last episodes, mean episode return, mean
episode length, and the curriculum stage.

`python -m training.plots RUN_DIR RUN_DIR ... --out PNG [--labels a,b,...] [--until STEPS]`:
several runs over each other (success, collision and timeout rates), for experiments such
as the reward scale; where every run has an `eval.csv` (trainer `eval_every`), a fourth
panel draws its greedy validation success (the mean over `eval_sets`) with the best point
marked.

`python -m training.plots --sweep TABLE.json TABLE.json ... --out PNG [--rename old=new,...]`:
reach rate against laser noise (paper Fig. 6) from the `--json` tables of several
`training.evaluate --noise ...` calls, e.g. a new model's sweep beside an earlier one on the
same seeds. A (method, set, noise) row given twice is refused; `--rename` gives a method of
the tables a clearer legend name.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Dict, List, Optional

import numpy as np

if TYPE_CHECKING:  # the simulator stack: imported only where a sweep is drawn
    from training.evaluate import Metrics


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


def plot_comparison(
    runs: Dict[str, Dict[str, np.ndarray]],
    out: Path,
    until: Optional[float] = None,
    validations: Optional[Dict[str, Dict[str, np.ndarray]]] = None,
) -> None:
    """Rates of several runs against env steps, one colour per run (label -> progress);
    with ``validations`` (label -> eval.csv columns) a fourth panel of validation success."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = 4 if validations else 3
    fig, axes = plt.subplots(panels, 1, figsize=(7, 2.7 * panels), sharex=True)
    last = until if until is not None else np.inf
    for label, progress in runs.items():
        keep = progress["step"] <= last
        steps = progress["step"][keep] / 1000.0
        for axis, key in zip(axes, ("success_rate", "collision_rate", "timeout_rate")):
            line = axis.plot(steps, progress[key][keep], label=label)[0]
        if validations:
            val = validations[label]
            keep = val["step"] <= last
            axes[3].plot(
                val["step"][keep] / 1000.0, val["mean"][keep], "o-", color=line.get_color()
            )
            if keep.any():
                best = int(np.argmax(val["mean"][keep]))
                axes[3].plot(
                    val["step"][keep][best] / 1000.0,
                    val["mean"][keep][best],
                    "*",
                    ms=14,
                    color=line.get_color(),
                )
    for axis, name in zip(axes, ("success", "collision", "timeout")):
        axis.set_ylabel(f"{name} rate (last episodes)")
        axis.set_ylim(0, 1.02)
        axis.grid(alpha=0.3)
    if validations:
        axes[3].set_ylabel("validation success (greedy)")
        axes[3].set_ylim(0, 1.02)
        axes[3].grid(alpha=0.3)
    axes[0].legend(loc="upper left")
    axes[-1].set_xlabel("env steps [k]")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def parse_rename(text: Optional[str]) -> Dict[str, str]:
    """`old=new,old2=new2` -> {old: new}; a malformed pair raises ValueError naming it."""
    mapping: Dict[str, str] = {}
    for pair in (text or "").split(","):
        if not pair.strip():
            continue
        old, sep, new = pair.partition("=")
        if not sep or not old.strip() or not new.strip():
            raise ValueError(f"--rename: {pair!r} is not OLD=NEW")
        mapping[old.strip()] = new.strip()
    return mapping


def read_sweeps(paths: List[Path], rename: Dict[str, str]) -> List[Metrics]:
    """The rows of several evaluate --json tables, renamed, each (method, set, noise) once."""
    from training.evaluate import Metrics

    rows: List[Metrics] = []
    seen: Dict[tuple, Path] = {}
    for path in paths:
        try:
            table = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: not a readable evaluate --json table ({exc})") from exc
        if not isinstance(table, list):
            raise ValueError(
                f"{path}: expected a list of rows (python -m training.evaluate --json)"
            )
        for i, entry in enumerate(table):
            try:
                row = Metrics(**entry)
            except TypeError as exc:
                raise ValueError(f"{path}: row {i} is not an evaluate row ({exc})") from exc
            row.method = rename.get(row.method, row.method)
            key = (row.method, row.test_set, float(row.noise_std))
            if key in seen:
                raise ValueError(
                    f"{path}: {row.method} on {row.test_set} at noise {row.noise_std} is also in "
                    f"{seen[key]}; --rename one of them"
                )
            seen[key] = path
            rows.append(row)
    if not rows:
        raise ValueError("no rows in the given tables")
    return rows


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.plots", description=__doc__)
    parser.add_argument("run_dir", type=Path, nargs="*")
    parser.add_argument(
        "--sweep", type=Path, nargs="+", help="evaluate --json tables: reach rate against noise"
    )
    parser.add_argument("--rename", help="with --sweep: old=new,... method names for the legend")
    parser.add_argument("--out", type=Path, help="PNG path (default RUN_DIR/training.png)")
    parser.add_argument("--labels", help="comma list, one per RUN_DIR (several runs)")
    parser.add_argument("--until", type=float, help="last env step to draw (several runs)")
    args = parser.parse_args(argv)
    if args.sweep:
        if args.run_dir or args.out is None:
            parser.error("--sweep takes evaluate tables only, and --out PNG")
        try:
            rows = read_sweeps(args.sweep, parse_rename(args.rename))
        except ValueError as exc:
            parser.error(str(exc))
        from training.evaluate import plot_noise

        plot_noise(rows, args.out)
        print(f"wrote {args.out}")
        return 0
    if args.rename:
        parser.error("--rename is for --sweep")
    if not args.run_dir:
        parser.error("give RUN_DIR(s), or --sweep TABLE.json ...")
    for run_dir in args.run_dir:
        if not (run_dir / "progress.csv").is_file():
            parser.error(f"{run_dir}/progress.csv not found: is {run_dir} a training run folder?")
    if len(args.run_dir) == 1:
        out = args.out or args.run_dir[0] / "training.png"
        progress = read_progress(args.run_dir[0] / "progress.csv")
        plot_training(progress, out, title=str(args.run_dir[0]))
    else:
        if args.out is None:
            parser.error("several runs need --out PNG")
        labels = args.labels.split(",") if args.labels else [str(d) for d in args.run_dir]
        if len(labels) != len(args.run_dir):
            parser.error(f"{len(labels)} labels for {len(args.run_dir)} runs")
        runs = {lab: read_progress(d / "progress.csv") for lab, d in zip(labels, args.run_dir)}
        validations = None
        if all((d / "eval.csv").is_file() for d in args.run_dir):
            validations = {
                lab: read_progress(d / "eval.csv") for lab, d in zip(labels, args.run_dir)
            }
        out = args.out
        plot_comparison(runs, out, args.until, validations)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
