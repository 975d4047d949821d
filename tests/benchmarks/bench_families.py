"""Scenario generation time per world family; numbers are printed, never asserted.

`python -m tests.benchmarks.bench_families` (no ROS needed) or `python -m tests.benchmarks
families`. Settings of the test sets: 10 m arena, goals 2-6 m, without and with 4 people;
`clutter` with 12 obstacles as in `static`. Each figure is `generate_scenario` alone (layout,
path check, people), over seeds 1,000,000 on.
"""

from __future__ import annotations

import time
from typing import Dict

from box2d_sim.loaders import load_model
from box2d_sim.scenario import FAMILIES, ScenarioConfig, generate_scenario
from box2d_sim.simulation import default_model_file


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


def run(graph=None, rospy=None) -> Dict[str, Dict[str, float]]:
    print("scenario generation, ms per world (layout + path check + people):")
    return {"generation": bench_generation()}


if __name__ == "__main__":
    run()
