"""Markdown tables from `training.evaluate --json` records, for RESULTS.md and the README.

    python tools/results_tables.py training/runs/eval-2026-12-20/deployed_500.json [...]
    python tools/results_tables.py --compare A.json B.json   # the same tasks, two records
    python tools/results_tables.py --time-to-goal d3qn,dwa A.json B.json

Every figure of a table is read from a record the evaluation program wrote; nothing here
computes a new score. `--compare` pairs the rows of two records by (method, set) and
prints both, for an A/B (e.g. a model against the shipped one on the same seeds).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional

NAMES = {"d3qn": "D3QN", "dwa": "DWA", "vfh": "VFH", "ppo": "PPO"}
COLUMNS = (
    ("success", "success_rate", ".3f"),
    ("collision", "collision_rate", ".3f"),
    ("of which standing still", "stationary_collision_rate", ".3f"),
    ("timeout", "timeout_rate", ".3f"),
    ("aborted", "aborted_rate", ".3f"),
    ("stalled", "stall_rate", ".3f"),
    ("reach steps", "reach_steps", ".1f"),
    ("mean \\|dw\\|", "mean_abs_delta_w", ".3f"),
    ("E_r", "expected_return", ".1f"),
)


def _cell(row: Dict[str, Any], key: str, fmt: str) -> str:
    value = row.get(key)
    return "-" if value is None else format(value, fmt)


def _label(row: Dict[str, Any], label: Optional[str] = None) -> str:
    """The planner's name; a record's label marks its D3QN rows (the planner whose settings
    the records compare; DWA, VFH and PPO run as the node runs them)."""
    name = NAMES.get(row["method"], row["method"])
    return f"{name} ({label})" if label and row["method"] == "d3qn" else name


def table(records: List[Dict[str, Any]], labels: Optional[List[str]] = None) -> str:
    header = "| planner | set | tasks | " + " | ".join(c[0] for c in COLUMNS) + " |"
    lines = [header, "|" + "---|" * (3 + len(COLUMNS))]
    for i, record in enumerate(records):
        label = labels[i] if labels else None
        for row in record["rows"]:
            cells = [_cell(row, key, fmt) for _, key, fmt in COLUMNS]
            noise = row.get("noise_std") or 0.0
            where = row["test_set"] + (f", noise {noise:g} m" if noise else "")
            lines.append(
                f"| {_label(row, label)} | {where} | {row['episodes']} | "
                + " | ".join(cells)
                + " |"
            )
    return "\n".join(lines)


def compare(a: Dict[str, Any], b: Dict[str, Any], labels: List[str]) -> str:
    """Rows of two records on the same sets, side by side per (method, set)."""
    rows_b = {(r["method"], r["test_set"]): r for r in b["rows"]}
    header = "| set | " + " | ".join(
        f"{name} {label}" for name in ("success", "collision", "\\|dw\\|") for label in labels
    )
    lines = [header + " |", "|" + "---|" * 7]
    for row in a["rows"]:
        other = rows_b.get((row["method"], row["test_set"]))
        if other is None:
            continue
        if row["episodes"] != other["episodes"]:
            raise SystemExit(f"{row['test_set']}: {row['episodes']} vs {other['episodes']} tasks")
        cells = []
        for key in ("success_rate", "collision_rate", "mean_abs_delta_w"):
            cells += [_cell(row, key, ".3f"), _cell(other, key, ".3f")]
        lines.append(f"| {row['test_set']} ({row['episodes']}) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def time_to_goal(a: Dict[str, Any], b: Dict[str, Any], method_a: str, method_b: str) -> str:
    """Mean sim time [s] of ``method_a`` (record a) and ``method_b`` (record b) on the tasks
    of each set that both reached (the results issue's time-to-goal comparison)."""

    def arrived(record, method):
        return {
            (t["set"], t["seed"]): t["sim_time"]
            for t in record["tasks"]
            if t["method"] == method and t["outcome"] == "arrived"
        }

    times_a, times_b = arrived(a, method_a), arrived(b, method_b)
    lines = [f"| set | both arrived | {method_a} mean time [s] | {method_b} mean time [s] |"]
    lines.append("|---|---|---|---|")
    for name in dict.fromkeys(key[0] for key in times_a):
        both = [k for k in times_a if k[0] == name and k in times_b]
        if not both:
            continue
        mean_a = sum(times_a[k] for k in both) / len(both)
        mean_b = sum(times_b[k] for k in both) / len(both)
        lines.append(f"| {name} | {len(both)} | {mean_a:.2f} | {mean_b:.2f} |")
    return "\n".join(lines)


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("records", nargs="+", type=Path, help="training.evaluate --json files")
    parser.add_argument("--labels", help="comma-separated label per record (for its D3QN rows)")
    parser.add_argument("--compare", action="store_true", help="two records side by side")
    parser.add_argument(
        "--time-to-goal",
        metavar="A,B",
        help="mean time of method A (first record) and B (second) on the tasks both reached",
    )
    args = parser.parse_args(argv)
    records = [json.loads(p.read_text()) for p in args.records]
    labels = args.labels.split(",") if args.labels else None
    if labels and len(labels) != len(records):
        parser.error("one label per record")
    for path, record in zip(args.records, records):
        print(f"<!-- {path}: {' '.join(record['command'])} at {record['code']} -->")
    if args.time_to_goal:
        if len(records) != 2:
            parser.error("--time-to-goal takes two records")
        method_a, method_b = args.time_to_goal.split(",")
        print(time_to_goal(records[0], records[1], method_a, method_b))
    elif args.compare:
        if len(records) != 2:
            parser.error("--compare takes two records")
        print(compare(records[0], records[1], labels or ["A", "B"]))
    else:
        print(table(records, labels))
    return 0


if __name__ == "__main__":
    sys.exit(main())
