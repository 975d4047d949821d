"""Markdown tables from `training.evaluate --json` records, for RESULTS.md and the README.

    python tools/results_tables.py training/runs/eval-2026-12-20/deployed_500.json [...]
    python tools/results_tables.py --compare A.json B.json   # the same tasks, two records
    python tools/results_tables.py --time-to-goal d3qn,dwa A.json B.json
    python tools/results_tables.py --seeds S0.json:mirror_on S1.json:mirror_on S2.json:...

Every figure of a table is read from a record the evaluation program wrote; nothing here
computes a new score. `--compare` pairs the rows of two records by (method, set) and
prints both, for an A/B (e.g. a model against the shipped one on the same seeds).
`--seeds` takes one record per training seed (``PATH:METHOD`` picks that planner's rows) and
prints, per set, each seed's figure and their mean and sample standard deviation: the spread
over training seeds the results issue asks for.
"""

from __future__ import annotations

import argparse
import json
import statistics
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


SEED_COLUMNS = (
    ("success", "success_rate"),
    ("collision", "collision_rate"),
    ("stalled", "stall_rate"),
    ("mean \\|dw\\|", "mean_abs_delta_w"),
)


def seed_rows(record: Dict[str, Any], method: str) -> Dict[str, Dict[str, Any]]:
    """``method``'s rows of a record by set; an error names the methods it has."""
    rows = {
        r["test_set"]: r for r in record["rows"] if r["method"] == method and not r.get("noise_std")
    }
    if not rows:
        have = sorted({r["method"] for r in record["rows"]})
        raise ValueError(f"no rows of method {method!r} (the record has {have})")
    return rows


def _mean_sd(values: List[float]) -> str:
    sd = statistics.stdev(values) if len(values) > 1 else float("nan")
    return f"{statistics.fmean(values):.3f} ± {sd:.3f}"


def seeds_table(per_seed: List[Dict[str, Dict[str, Any]]], labels: List[str]) -> str:
    """One row per (set, figure): each seed's value, then mean ± sample standard deviation.
    Only the sets every seed's record has, with the same task count; a last row per figure
    averages the sets (each seed's mean over the sets first, then across seeds)."""
    sets = [name for name in per_seed[0] if all(name in rows for rows in per_seed)]
    if not sets:
        raise ValueError("the records share no test set")
    for name in sets:
        counts = {rows[name]["episodes"] for rows in per_seed}
        if len(counts) > 1:
            raise ValueError(
                f"{name}: the seeds' records have different task counts {sorted(counts)}"
            )
    header = "| set | tasks | figure | " + " | ".join(labels) + " | mean ± sd |"
    lines = [header, "|" + "---|" * (4 + len(labels))]
    for title, key in SEED_COLUMNS:
        for name in sets:
            values = [rows[name].get(key) for rows in per_seed]
            if any(v is None for v in values):
                continue
            cells = [format(v, ".3f") for v in values]
            lines.append(
                f"| {name} | {per_seed[0][name]['episodes']} | {title} | "
                + " | ".join(cells)
                + f" | {_mean_sd(values)} |"
            )
        means = [statistics.fmean(rows[n][key] for n in sets) for rows in per_seed]
        cells = [format(v, ".3f") for v in means]
        lines.append(
            f"| mean of {len(sets)} sets | - | {title} | "
            + " | ".join(cells)
            + f" | {_mean_sd(means)} |"
        )
    return "\n".join(lines)


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "records", nargs="+", help="training.evaluate --json files (PATH:METHOD with --seeds)"
    )
    parser.add_argument("--labels", help="comma-separated label per record (for its D3QN rows)")
    parser.add_argument("--compare", action="store_true", help="two records side by side")
    parser.add_argument(
        "--time-to-goal",
        metavar="A,B",
        help="mean time of method A (first record) and B (second) on the tasks both reached",
    )
    parser.add_argument(
        "--seeds",
        action="store_true",
        help="one record per training seed, PATH:METHOD each: per-seed figures, mean and spread",
    )
    args = parser.parse_args(argv)
    methods: List[Optional[str]] = [None] * len(args.records)
    if args.seeds:
        if len(args.records) < 2:
            parser.error("--seeds takes at least two records (one per training seed)")
        paths, methods = [], []
        for item in args.records:
            path, sep, method = item.rpartition(":")
            if not sep or not path or not method:
                parser.error(f"--seeds: {item!r} is not PATH:METHOD")
            paths.append(Path(path))
            methods.append(method)
    else:
        paths = [Path(item) for item in args.records]
    for path in paths:
        if not path.is_file():
            parser.error(f"no such record: {path}")
    records = [json.loads(p.read_text()) for p in paths]
    labels = args.labels.split(",") if args.labels else None
    if labels and len(labels) != len(records):
        parser.error("one label per record")
    for path, record in zip(paths, records):
        print(f"<!-- {path}: {' '.join(record['command'])} at {record['code']} -->")
    if args.seeds:
        try:
            per_seed = [seed_rows(r, m) for r, m in zip(records, methods)]
            print(seeds_table(per_seed, labels or [f"seed {i}" for i in range(len(records))]))
        except ValueError as exc:
            parser.error(str(exc))
    elif args.time_to_goal:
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
