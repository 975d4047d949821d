"""One example world per family of the scenario generator: start, goal and the A* plan.

    .venv/bin/python tools/plot_families.py docs/families.png [--seed 0]

Each panel is the first world from `--seed` on (goals 2-6 m, the test sets' range, no
people) rasterised at 0.05 m, with the robot's footprint at the start, the goal, and the
plan of `drl_local_planner.global_planner.plan_path` for the shipped 0.2 m robot. `traps`
gets two panels, the first world of each kind (a U-trap across the way, a wall with narrow
passages).
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import List, Tuple

import numpy as np

from box2d_sim.loaders import load_model
from box2d_sim.scenario import FAMILIES, Scenario, ScenarioConfig, generate_scenario
from box2d_sim.simulation import default_model_file
from drl_local_planner.global_planner import path_length, plan_path

RESOLUTION = 0.05


def example_worlds(seed: int) -> List[Tuple[str, int, Scenario]]:
    """(title, seed, scenario): the first world of each family from `seed` on."""
    model = load_model(default_model_file())
    out = []
    for family in FAMILIES:
        cfg = ScenarioConfig(
            family=family, num_static=12, num_moving=0, min_goal_distance=2.0,
            max_goal_distance=6.0,
        )  # fmt: skip
        if family != "traps":
            out.append((family, seed, generate_scenario(cfg, model, seed)))
            continue
        found = {}
        s = seed
        while len(found) < 2:
            scenario = generate_scenario(cfg, model, s)
            kind = "passage" if "passages" in scenario.features else "U-trap"
            found.setdefault(kind, (s, scenario))
            s += 1
        for kind in ("U-trap", "passage"):
            out.append((f"traps ({kind})", *found[kind]))
    return out


def plot_families(path: str, seed: int = 0) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    model = load_model(default_model_file())
    radius = model.bounding_radius
    worlds = example_worlds(seed)
    fig, axes = plt.subplots(2, 3, figsize=(13.5, 9.3))
    for ax, (title, world_seed, scenario) in zip(axes.flat, worlds):
        xmin, ymin, xmax, ymax = scenario.world.bounds
        cols = round((xmax - xmin) / RESOLUTION)
        rows = round((ymax - ymin) / RESOLUTION)
        grid = scenario.world.rasterize(RESOLUTION, (xmin, ymin), cols, rows)
        plan = plan_path(
            grid.astype(np.int8), RESOLUTION, (xmin, ymin), scenario.start[:2], scenario.goal,
            radius,
        )  # fmt: skip
        ax.imshow(
            grid > 0, origin="lower", extent=(xmin, xmax, ymin, ymax), cmap="Greys",
            vmin=0, vmax=1.6, interpolation="nearest",
        )  # fmt: skip
        ax.plot(plan[:, 0], plan[:, 1], color="tab:blue", lw=1.6, label="A* plan")
        sx, sy, yaw = scenario.start
        ax.add_patch(plt.Circle((sx, sy), radius, color="tab:green", alpha=0.8))
        ax.arrow(sx, sy, 0.45 * np.cos(yaw), 0.45 * np.sin(yaw), width=0.03, color="k")
        ax.plot(*scenario.goal, marker="*", ms=15, color="tab:red", ls="none", label="goal")
        ax.set_title(f"{title}, seed {world_seed}: plan {path_length(plan):.1f} m", fontsize=11)
        ax.set_xlim(xmin - 0.15, xmax + 0.15)
        ax.set_ylim(ymin - 0.15, ymax + 0.15)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=8)
    axes.flat[0].legend(loc="upper right", fontsize=8)
    fig.suptitle(
        "Scenario generator families (goals 2-6 m; robot radius 0.2 m in green; 10 m arena)",
        fontsize=12,
    )
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="tools/plot_families.py", description=__doc__)
    parser.add_argument("out", help="PNG to write, e.g. docs/families.png")
    parser.add_argument("--seed", type=int, default=0, help="first seed tried per family")
    args = parser.parse_args(argv)
    plot_families(args.out, args.seed)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
