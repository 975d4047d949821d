"""`python -m tests.benchmarks [NAME ...]`: run benchmarks against a private rosmaster.

Prints one line per figure; `--json FILE` also writes them as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
from pathlib import Path

from tests.benchmarks import bench_cpu, bench_families, bench_planner, bench_sim, bench_training
from tests.rosgraph_harness import RosGraph

SUITES = {
    "sim": bench_sim.run,
    "planner": bench_planner.run,
    "training": bench_training.run,
    "families": bench_families.run,
    "cpu": bench_cpu.run,
}


def main() -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.benchmarks")
    parser.add_argument("names", nargs="*", help=f"suites out of {sorted(SUITES)} (default: all)")
    parser.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    args = parser.parse_args()
    names = args.names or list(SUITES)
    unknown = sorted(set(names) - set(SUITES))
    if unknown:
        parser.error(f"unknown suite(s) {unknown}; known: {sorted(SUITES)}")
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}"
    )
    with tempfile.TemporaryDirectory(prefix="bench-") as tmp:
        graph = RosGraph(Path(tmp))
        graph.start_master()
        os.environ.update(ROS_MASTER_URI=graph.uri, ROS_IP="127.0.0.1")
        try:
            import rospy

            rospy.init_node("bench_client", anonymous=True, disable_signals=True)
            results = {name: SUITES[name](graph, rospy) for name in names}
        finally:
            graph.stop_all()
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
