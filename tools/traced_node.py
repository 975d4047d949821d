"""planner_node under tracemalloc: where its Python allocations grow (tools/soak.py
--tracemalloc).

    python tools/traced_node.py --out FILE [--warmup 120] [--every 60] -- [planner_node args]

Starts tracemalloc (5 frames), runs drl_local_planner.planner_node's main with the given
arguments, and from a thread writes one JSON line to FILE every `--every` wall seconds: the
traced total, and the 15 source lines whose allocations grew most since a baseline taken
`--warmup` seconds in (so start-up allocations, the model and the first tf buffers, are not
counted as growth). Tracing slows every allocation: a diagnosis, not a timing run.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import threading
import time
import tracemalloc
from pathlib import Path
from typing import List

REPO_ROOT = Path(__file__).resolve().parents[1]


def short_name(filename: str) -> str:
    """A source file as a record names it: relative to the repository, a library by its
    package path, never this machine's folders."""
    path = Path(filename)
    with contextlib.suppress(ValueError):
        return str(path.resolve().relative_to(REPO_ROOT))
    for marker in ("site-packages", "dist-packages"):
        if marker in path.parts:
            return "/".join(path.parts[path.parts.index(marker) + 1 :])
    python = next((p for p in path.parts if p.startswith("python3")), None)
    if python is not None:
        return "/".join(path.parts[path.parts.index(python) + 1 :])
    return path.name


def _watch(path: str, warmup: float, every: float) -> None:
    time.sleep(warmup)
    baseline = tracemalloc.take_snapshot()
    started = time.monotonic()
    while True:
        time.sleep(every)
        snapshot = tracemalloc.take_snapshot()
        current, peak = tracemalloc.get_traced_memory()
        top = snapshot.compare_to(baseline, "lineno")[:15]
        record = {
            "since_baseline_s": round(time.monotonic() - started, 1),
            "traced_mb": current / 2**20,
            "peak_mb": peak / 2**20,
            "top_growth": [
                {
                    "where": f"{short_name(stat.traceback[0].filename)}:{stat.traceback[0].lineno}",
                    "size_diff_kb": stat.size_diff / 1024,
                    "count_diff": stat.count_diff,
                }
                for stat in top
            ],
        }
        with open(path, "a") as stream:
            stream.write(json.dumps(record) + "\n")


def main(argv: List[str]) -> int:
    parser = argparse.ArgumentParser(prog="tools/traced_node.py")
    parser.add_argument("--out", required=True, help="JSON lines file to append to")
    parser.add_argument("--warmup", type=float, default=120.0, help="wall s before the baseline")
    parser.add_argument("--every", type=float, default=60.0, help="wall s between records")
    parser.add_argument("node_args", nargs="*", help="planner_node's arguments (after --)")
    args = parser.parse_args(argv)
    tracemalloc.start(5)
    threading.Thread(target=_watch, args=(args.out, args.warmup, args.every), daemon=True).start()
    from drl_local_planner.planner_node import main as planner_main

    return planner_main(["planner_node", *args.node_args])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
