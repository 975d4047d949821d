"""Scenario generation time per world family; numbers are printed, never asserted.

`python -m tests.benchmarks.bench_families` (no ROS needed) or `python -m tests.benchmarks
families`. Settings of the test sets: 10 m arena, goals 2-6 m, without and with 4 people;
`clutter` with 12 obstacles as in `static`. Each figure is `generate_scenario` alone (layout,
path check, people), over seeds 1,000,000 on. The free-space goal distance of the
path-progress reward (`training.goal_distance`, once per training episode) is timed on the
same worlds, rasterised at 0.05 m as a training episode rasterises them.
"""

from __future__ import annotations

import time
from typing import Dict

from box2d_sim.loaders import load_model
from box2d_sim.scenario import FAMILIES, ScenarioConfig, generate_scenario
from box2d_sim.simulation import default_model_file
from training.goal_distance import GoalDistanceField

RESOLUTION = 0.05


def bench_generation(worlds: int = 100) -> Dict[str, float]:
    model = load_model(default_model_file())
    out: Dict[str, float] = {}
    for family in FAMILIES:
        for people in (0, 4):
            cfg = ScenarioConfig(
                family=family, num_static=12, num_moving=people, min_goal_distance=2.0,
                max_goal_distance=6.0,
            )  # fmt: skip
            generate_scenario(cfg, model, 0)  # warm-up (imports, caches)
            start = time.perf_counter()
            for seed in range(1_000_000, 1_000_000 + worlds):
                generate_scenario(cfg, model, seed)
            ms = 1e3 * (time.perf_counter() - start) / worlds
            key = f"{family}{'_moving' if people else ''}_ms_per_world"
            out[key] = ms
            print(f"  {key:32s} {ms:7.1f}")
    return out


def bench_goal_distance(worlds: int = 50) -> Dict[str, float]:
    model = load_model(default_model_file())
    out: Dict[str, float] = {}
    for family in FAMILIES:
        cfg = ScenarioConfig(
            family=family, num_static=12, num_moving=0, min_goal_distance=2.0,
            max_goal_distance=6.0,
        )  # fmt: skip
        rasters = []
        for seed in range(1_000_000, 1_000_000 + worlds):
            scenario = generate_scenario(cfg, model, seed)
            xmin, ymin, xmax, ymax = scenario.world.bounds
            cols, rows = round((xmax - xmin) / RESOLUTION), round((ymax - ymin) / RESOLUTION)
            grid = scenario.world.rasterize(RESOLUTION, (xmin, ymin), cols, rows)
            rasters.append((grid.astype("int8"), (xmin, ymin), scenario.goal))
        GoalDistanceField(rasters[0][0], RESOLUTION, rasters[0][1], rasters[0][2], 0.2)  # warm-up
        start = time.perf_counter()
        for grid, origin, goal in rasters:
            GoalDistanceField(grid, RESOLUTION, origin, goal, model.bounding_radius)
        ms = 1e3 * (time.perf_counter() - start) / worlds
        key = f"{family}_ms_per_field"
        out[key] = ms
        print(f"  {key:32s} {ms:7.1f}")
    return out


def run(graph=None, rospy=None) -> Dict[str, Dict[str, float]]:
    print("scenario generation, ms per world (layout + path check + people):")
    generation = bench_generation()
    print("free-space goal distance (reward.progress: path), ms per episode's field:")
    return {"generation": generation, "goal_distance": bench_goal_distance()}


if __name__ == "__main__":
    run()
