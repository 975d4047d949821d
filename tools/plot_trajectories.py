"""The paths the deployed planners drive, one test task per set (the paper's Fig. 5).

    .venv/bin/python tools/plot_trajectories.py docs/trajectories.png [MODEL ...]
        [--planners d3qn,dwa] [--sets static,moving,posts,office,warehouse,traps] [--seed N]

Each panel is the first task (seed `--seed`, default the test range's first) of one set of
`training.evaluate`, run by `training.evaluate.run_task`, the deployed decision path (the
planner inside the safety layer, the node's goal bookkeeping and recoveries): the static
world as the global planner rasterises it, the start, the goal, and each planner's path with
its outcome. Not chosen: the first task of each set, whatever happens on it. People (the
moving sets) are drawn where they stand when the last planner's run ends.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Dict, List, Tuple

import numpy as np

from training.evaluate import (
    TEST_SEED,
    build_planners,
    generated_set,
    make_env,
    model_names,
    run_task,
)

COLOURS = ("tab:blue", "tab:orange", "tab:purple", "tab:brown")
DEFAULT_SETS = "static,moving,posts,office,warehouse,traps"


def run_set(name: str, seed: int, planners: Dict[str, object]) -> Dict[str, object]:
    """One task of set `name`, each planner from the same start: the world and the runs."""
    task_set = generated_set(name, seed, 1)
    task = task_set.tasks[0]
    env = make_env(task_set)
    runs: List[Tuple[str, Dict, np.ndarray]] = []
    try:
        for label, planner in planners.items():
            trace: List[Tuple[float, float, float]] = []
            record = run_task(env, planner, task, trace=trace)
            runs.append((label, record, np.asarray(trace)))
        grid, resolution, origin = env._static
        people = np.asarray(env.sim.world.moving_circles()).reshape(-1, 3)
        goal = tuple(env.task.goal)
    finally:
        env.close()
    return {"task": task, "grid": grid, "resolution": resolution, "origin": origin,
            "people": people, "goal": goal, "runs": runs}  # fmt: skip


def plot(path: str, panels: List[Tuple[str, Dict[str, object]]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = 3
    rows = (len(panels) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 5.2 * rows), squeeze=False)
    for ax in axes.flat[len(panels) :]:
        ax.axis("off")
    for ax, (name, panel) in zip(axes.flat, panels):
        grid = panel["grid"]
        res, (ox, oy) = panel["resolution"], panel["origin"]
        extent = (ox, ox + grid.shape[1] * res, oy, oy + grid.shape[0] * res)
        ax.imshow(grid > 0, origin="lower", extent=extent, cmap="Greys", vmin=0, vmax=1.6,
                  interpolation="nearest")  # fmt: skip
        for cx, cy, r in panel["people"]:
            ax.add_patch(plt.Circle((cx, cy), r, color="tab:pink", alpha=0.6))
        lines = []
        for colour, (label, record, trace) in zip(COLOURS, panel["runs"]):
            ax.plot(trace[:, 0], trace[:, 1], color=colour, lw=1.8, label=label)
            ax.plot(*trace[-1, :2], marker="x", ms=8, color=colour, ls="none")
            lines.append(f"{label}: {record['outcome']}, {record['steps']} steps")
        start = panel["runs"][0][2][0]
        ax.add_patch(plt.Circle(start[:2], 0.2, color="tab:green", alpha=0.8))
        ax.plot(*panel["goal"], marker="*", ms=15, color="tab:red", ls="none")
        ax.set_title(f"{name} (seed {panel['task'].seed})\n" + "\n".join(lines), fontsize=8)
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    axes.flat[0].legend(loc="upper right", fontsize=8)
    fig.suptitle(
        "Deployed planners on the first test task of each set (start green, goal red star, "
        "end x, people pink at the end)",
        fontsize=11,
    )
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="tools/plot_trajectories.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("out", help="PNG to write, e.g. docs/trajectories.png")
    parser.add_argument("models", nargs="*", help="D3QN checkpoint(s); default the shipped one")
    parser.add_argument("--planners", default="d3qn,dwa")
    parser.add_argument("--names", default=None, help="labels of the models, comma-separated")
    parser.add_argument("--sets", default=DEFAULT_SETS)
    parser.add_argument("--seed", type=int, default=TEST_SEED, help="the task's seed")
    args = parser.parse_args(argv)
    kinds = [k for k in args.planners.split(",") if k]
    names = model_names(args.models, args.names, [k for k in kinds if k != "d3qn"])
    if isinstance(names, str):
        parser.error(names)
    planners = build_planners(args.models, names, kinds, None, "torch")
    panels = []
    for name in [s for s in args.sets.split(",") if s]:
        panels.append((name, run_set(name, args.seed, planners)))
        outcomes = ", ".join(f"{label} {r['outcome']}" for label, r, _ in panels[-1][1]["runs"])
        print(f"{name}: {outcomes}")
    plot(args.out, panels)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
