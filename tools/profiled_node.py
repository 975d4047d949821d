"""planner_node with cProfile around each control cycle: where a cycle's time goes.

    python tools/profiled_node.py --out FILE [--cycles 60] -- [planner_node args]

Runs drl_local_planner.planner_node's main with ``PlannerNode._cycle`` wrapped in one
cProfile.Profile, enabled only while a cycle runs, and after ``--cycles`` cycles writes FILE
(JSON): the cycles profiled, the wall ms per cycle, and the functions with the most
cumulative time, in ms per cycle. cProfile slows Python-heavy code: read the shares, not the
absolute times. Used by ``python -m tests.benchmarks.bench_cpu --node-profile``.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import sys
import time
from pathlib import Path
from typing import Any, Dict, List

sys.path.insert(0, str(Path(__file__).resolve().parent))

from traced_node import short_name


def summary(profile: cProfile.Profile, cycles: int, wall_s: float, top: int = 25) -> Dict:
    stats = pstats.Stats(profile)
    rows: List[Dict[str, Any]] = []
    for (filename, line, name), (_, calls, tottime, cumtime, _) in stats.stats.items():
        rows.append(
            {
                "function": f"{short_name(filename)}:{line}({name})",
                "calls_per_cycle": calls / cycles,
                "cumulative_ms_per_cycle": 1e3 * cumtime / cycles,
                "own_ms_per_cycle": 1e3 * tottime / cycles,
            }
        )
    rows.sort(key=lambda r: -r["cumulative_ms_per_cycle"])
    return {"cycles": cycles, "wall_ms_per_cycle": 1e3 * wall_s / cycles, "top": rows[:top]}


def main(argv: List[str]) -> int:
    parser = argparse.ArgumentParser(prog="tools/profiled_node.py")
    parser.add_argument("--out", required=True, help="JSON file to write")
    parser.add_argument("--cycles", type=int, default=60, help="cycles to profile")
    parser.add_argument("node_args", nargs="*", help="planner_node's arguments (after --)")
    args = parser.parse_args(argv)
    from drl_local_planner import planner_node

    profile = cProfile.Profile()
    inner = planner_node.PlannerNode._cycle
    state = {"cycles": 0, "wall": 0.0}

    def profiled(self, *cycle_args, **cycle_kwargs):
        start = time.perf_counter()
        profile.enable()
        try:
            return inner(self, *cycle_args, **cycle_kwargs)
        finally:
            profile.disable()
            state["wall"] += time.perf_counter() - start
            state["cycles"] += 1
            if state["cycles"] == args.cycles:
                record = summary(profile, state["cycles"], state["wall"])
                Path(args.out).write_text(json.dumps(record, indent=2))

    planner_node.PlannerNode._cycle = profiled
    return planner_node.main(["planner_node", *args.node_args])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
