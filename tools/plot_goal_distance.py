"""The two progress potentials of the reward on one U-trap world, side by side.

    .venv/bin/python tools/plot_goal_distance.py docs/goal_distance.png [--seed 0]

Left: the straight-line distance to the goal (``reward.progress: straight``, the paper's).
Right: the distance through free space for the shipped 0.2 m robot
(``reward.progress: path``, ``training.goal_distance``). The world is the first traps world
from ``--seed`` on that holds a U-trap (goals 2-6 m, no people), rasterised at 0.05 m as a
training episode rasterises it. Contours every 0.5 m; the progress term pays 100 per metre
of descent, so where the left panel's contours close round the trap's bottom, the way out
is paid for as a loss.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from box2d_sim.loaders import load_model
from box2d_sim.scenario import ScenarioConfig, generate_scenario
from box2d_sim.simulation import default_model_file
from training.goal_distance import GoalDistanceField

RESOLUTION = 0.05


def first_u_trap(seed: int):
    """(seed, scenario) of the first traps world from ``seed`` on that is a U-trap."""
    model = load_model(default_model_file())
    cfg = ScenarioConfig(
        family="traps", num_static=12, num_moving=0, min_goal_distance=2.0, max_goal_distance=6.0
    )
    for s in range(seed, seed + 100):
        scenario = generate_scenario(cfg, model, s)
        if "passages" not in scenario.features:
            return s, scenario
    raise RuntimeError(f"no U-trap world in seeds {seed}..{seed + 99}")


def plot_goal_distance(path: str, seed: int = 0) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    radius = load_model(default_model_file()).bounding_radius
    world_seed, scenario = first_u_trap(seed)
    xmin, ymin, xmax, ymax = scenario.world.bounds
    cols = round((xmax - xmin) / RESOLUTION)
    rows = round((ymax - ymin) / RESOLUTION)
    grid = scenario.world.rasterize(RESOLUTION, (xmin, ymin), cols, rows).astype(np.int8)
    free_space = GoalDistanceField(grid, RESOLUTION, (xmin, ymin), scenario.goal, radius)
    blocked = free_space.blocked
    xs = xmin + (np.arange(cols) + 0.5) * RESOLUTION
    ys = ymin + (np.arange(rows) + 0.5) * RESOLUTION
    straight = np.hypot(xs[None, :] - scenario.goal[0], ys[:, None] - scenario.goal[1])
    panels = [
        ("straight-line distance (progress: straight)", straight),
        ("free-space distance (progress: path)", free_space.field),
    ]
    fig, axes = plt.subplots(1, 2, figsize=(12.5, 5.6))
    top = float(max(straight.max(), free_space.field.max()))
    for ax, (title, values) in zip(axes, panels):
        image = ax.imshow(
            values, origin="lower", extent=(xmin, xmax, ymin, ymax), cmap="viridis",
            vmin=0.0, vmax=top, interpolation="nearest",
        )  # fmt: skip
        ax.contour(xs, ys, values, levels=np.arange(0.5, top, 0.5), colors="w", linewidths=0.5)
        # Grey: where the robot's centre cannot be (obstacles inflated by its radius).
        ax.imshow(
            np.ma.masked_where(~blocked, np.where(grid >= 65, 1.0, 0.45)), origin="lower",
            extent=(xmin, xmax, ymin, ymax), cmap="Greys", vmin=0.0, vmax=1.0,
            interpolation="nearest", zorder=3,
        )  # fmt: skip
        sx, sy, _ = scenario.start
        ax.add_patch(plt.Circle((sx, sy), radius, color="tab:orange", zorder=4))
        ax.plot(*scenario.goal, marker="*", ms=15, color="tab:red", ls="none", zorder=4)
        start_value = values[int((sy - ymin) / RESOLUTION), int((sx - xmin) / RESOLUTION)]
        ax.set_title(f"{title}\nstart {start_value:.2f} m from the goal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
    fig.colorbar(image, ax=axes, shrink=0.8, label="distance to the goal [m]")
    fig.suptitle(f"traps world, seed {world_seed}: the potential of the progress reward")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", help="PNG to write")
    parser.add_argument("--seed", type=int, default=0, help="first world seed to look at")
    args = parser.parse_args(argv)
    plot_goal_distance(args.out, args.seed)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
