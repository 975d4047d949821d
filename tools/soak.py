"""Soak: thousands of goals through the whole ROS graph, with the nodes measured as it runs.

    .venv/bin/python tools/soak.py [--goals 2000] [--seed 0] [--real-time-factor 2]
        [--planner d3qn] [--world FILE] [--record docs/soak/NAME.json] [--tracemalloc]

`make soak` runs it (ARGS="..." for options). The graph is bringup's (`rosrun
drl_local_planner bringup`: private master, sim_node with its people, costmap_node,
planner_node), driven through the `move_base` action with goals drawn here: free cells of
the world at least GOAL_CLEARANCE_M from static geometry, reachable from the start for the
robot's footprint, 1.5-6 m from the goal before (seeded, so a run can be repeated).

While it drives, this process samples every node's resident memory (VmRSS) and listens to
planner_node's `~cycle_stats` (compute ms per cycle, costmap age), to `/scan` against
`/move_base/local_costmap/costmap(_updates)` (costmap_node's scan-to-grid latency as a
client sees it), to `/clock` (the real-time factor reached) and to `/cmd_vel` (commands per
sim second while a goal is active: 5 at the 5 Hz controller, fewer means dropped cycles).

The record (JSON: command, commit, settings, every figure, the RSS series) goes to
`--record` or to the output folder, with the same report as text beside it. Outcomes per
goal: success (reached, no collision), collision, stall (aborted: no progress after every
recovery behaviour), timeout, other abort (the reason is kept); and what the nodes did
wrong, if anything: a node that died, exceptions in a node's log, safety stops on stale or
missing input. Memory growth is judged after a warm-up: the least-squares slope of RSS over
wall time and the difference between the two halves of the run. `--tracemalloc` runs
planner_node under tools/traced_node.py, which writes the Python allocations that grew (a
diagnosis run: tracing slows every allocation, so its latency figures are not the node's).
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import re
import shlex
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
GOAL_CLEARANCE_M = 0.45
"""Least distance from a goal to static geometry: the robot's 0.2 m radius, the costmap's
inscribed cells and a margin, so a goal is never inside the inflated stop zone."""
GOAL_DISTANCE_M = (1.5, 6.0)
CONTROL_HZ = 5.0
PERSON = "person_"
"""Name prefix of the simulator's people (what /sim/collision reports they are)."""
COSTMAP_TIMEOUT_S = 0.5
"""planner_node's ~costmap_timeout: an older costmap stops the robot."""
WARMUP_FRACTION = 0.1
"""RSS growth and the 'start' latency window skip / use this first part of the run."""
WINDOW_FRACTION = 0.1
"""The 'start' and 'end' latency windows: this fraction of the run's wall time each."""

STALL = re.compile(r"no progress|oscillating")
# Lines of a node's log that say the node, not the policy, went wrong.
NODE_PROBLEMS = {
    "exception": re.compile(r"Traceback|bad callback|goal loop error|planner error"),
    "stale or missing input": re.compile(
        r"command zeroed: .*(old \(timeout|no \w+ received|stamped .* in the future|"
        r"no valid costmap|clock stopped|no publisher connected)"
    ),
    "rejected message": re.compile(r"rejected"),
}


# ---------------------------------------------------------------------------------- pure part


def soak_goals(
    grid: np.ndarray,
    resolution: float,
    origin: Tuple[float, float],
    start: Tuple[float, float],
    count: int,
    seed: int,
    robot_radius: float = 0.2,
    clearance: float = GOAL_CLEARANCE_M,
    distance: Tuple[float, float] = GOAL_DISTANCE_M,
) -> List[Tuple[float, float]]:
    """`count` goals on an occupancy raster (0 free, 100 occupied, row 0 at `origin`): cell
    centres at least `clearance` from occupied cells, in the footprint's free space connected
    to `start`, each `distance` m from the one before (the first from `start`)."""
    import cv2

    occupied = (np.asarray(grid) >= 50).astype(np.uint8)
    # Distance of every cell centre to the nearest occupied cell, in metres.
    free_dist = cv2.distanceTransform((1 - occupied).astype(np.uint8), cv2.DIST_L2, 5)
    free_dist = free_dist * resolution
    passable = (free_dist > robot_radius).astype(np.uint8)
    _, labels = cv2.connectedComponents(passable, connectivity=4)
    sc = int((start[0] - origin[0]) / resolution)
    sr = int((start[1] - origin[1]) / resolution)
    if not (0 <= sr < grid.shape[0] and 0 <= sc < grid.shape[1]) or not passable[sr, sc]:
        raise ValueError(f"start {start} is not in the footprint's free space")
    rows, cols = np.nonzero((labels == labels[sr, sc]) & (free_dist >= clearance))
    if rows.size == 0:
        raise ValueError(f"no cell {clearance} m from obstacles is reachable from {start}")
    xs = origin[0] + (cols + 0.5) * resolution
    ys = origin[1] + (rows + 0.5) * resolution
    rng = np.random.default_rng(seed)
    goals: List[Tuple[float, float]] = []
    previous = start
    for i in range(count):
        d = np.hypot(xs - previous[0], ys - previous[1])
        ok = np.flatnonzero((d >= distance[0]) & (d <= distance[1]))
        if ok.size == 0:
            raise ValueError(f"goal {i + 1}: no free cell {distance} m from {previous}")
        j = int(ok[rng.integers(ok.size)])
        previous = (round(float(xs[j]), 3), round(float(ys[j]), 3))
        goals.append(previous)
    return goals


def outcome(goal: Dict[str, Any]) -> str:
    """success, collision, stall, timeout or aborted, from a bringup metrics.json goal."""
    if goal["success"]:
        return "success"
    if goal["collisions"]:
        return "collision"
    if goal["state"] == "TIMEOUT":
        return "timeout"
    if goal["state"] == "ABORTED" and STALL.search(goal.get("reason", "")):
        return "stall"
    return "aborted"


def percentiles(values: Sequence[float]) -> Optional[Dict[str, float]]:
    if len(values) == 0:
        return None
    arr = np.asarray(values, dtype=float)
    return {
        "n": int(arr.size),
        "p50": float(np.percentile(arr, 50)),
        "p99": float(np.percentile(arr, 99)),
        "max": float(arr.max()),
    }


def windows(samples: Sequence[Tuple[float, float]], t0: float, t1: float) -> Dict[str, Any]:
    """p50/p99 of (wall time, value) samples in the first and the last WINDOW_FRACTION of
    [t0, t1]."""
    span = max(t1 - t0, 1e-9)
    start = [v for t, v in samples if t <= t0 + WINDOW_FRACTION * span]
    end = [v for t, v in samples if t >= t1 - WINDOW_FRACTION * span]
    return {
        "start": percentiles(start),
        "end": percentiles(end),
        "all": percentiles([v for _, v in samples]),
    }


def rss_growth(series: Sequence[Tuple[float, float]]) -> Dict[str, Any]:
    """(wall s, MB) samples -> start/end/max, and after the warm-up: slope (MB per hour,
    least squares) and second-half mean minus first-half mean (MB)."""
    if len(series) < 2:
        return {"samples": len(series)}
    t = np.array([s[0] for s in series], dtype=float)
    mb = np.array([s[1] for s in series], dtype=float)
    out: Dict[str, Any] = {
        "samples": len(series),
        "start_mb": float(mb[0]),
        "end_mb": float(mb[-1]),
        "max_mb": float(mb.max()),
        "growth_mb": float(mb[-1] - mb[0]),
    }
    keep = t >= t[0] + WARMUP_FRACTION * (t[-1] - t[0])
    if keep.sum() >= 4:
        tw, mw = t[keep], mb[keep]
        slope = float(np.polyfit(tw - tw[0], mw, 1)[0]) * 3600.0
        half = len(mw) // 2
        out.update(
            after_warmup_mb=[float(mw[0]), float(mw[-1])],
            slope_mb_per_h=slope,
            half_difference_mb=float(mw[half:].mean() - mw[:half].mean()),
            warmup_s=float(tw[0] - t[0]),
        )
    return out


def log_problems(text: str) -> Dict[str, int]:
    return {name: len(pattern.findall(text)) for name, pattern in NODE_PROBLEMS.items()}


LOG_LINE = re.compile(r"^\[(?:WARN|ERROR|FATAL)\] \[[\d.]+, ([\d.]+)\]: (.*)$", re.MULTILINE)


def input_faults(text: str) -> List[float]:
    """Sim times of planner_node's warnings that it stopped the robot for a stale or missing
    input (throttled: at most one every few seconds)."""
    stale = NODE_PROBLEMS["stale or missing input"]
    return [float(t) for t, line in LOG_LINE.findall(text) if stale.search(line)]


def format_report(report: Dict[str, Any]) -> str:
    s = report["summary"]
    lines = [
        f"soak: {s['goals']} of {report['settings']['goals']} goals, {report['settings']['world']}"
        f", planner {report['settings']['planner']}, real-time factor "
        f"{report['settings']['real_time_factor']:g} (reached {report['achieved_rtf']:.2f}), "
        f"wall {report['wall_s'] / 60:.1f} min, sim {report['sim_s'] / 60:.1f} min",
        f"  success {s['success']} ({s['success_rate']:.3f}), collision {s['collision']} "
        f"(with a person {s.get('collisions_with_people', 'n/a')}, robot standing "
        f"{s['collisions_standing']}), stall {s['stall']}, timeout "
        f"{s['timeout']}, other abort {s['aborted']}",
        f"  commands per active sim second {report['command_rate_hz']:.2f} "
        f"(controller {CONTROL_HZ:g} Hz)",
    ]
    if report.get("error"):
        lines.append(f"  RUN STOPPED EARLY: {report['error']}")
    for name, node in report["nodes"].items():
        rss = node["rss"]
        if "start_mb" not in rss:
            continue
        text = (
            f"  {name}: RSS {rss['start_mb']:.1f} -> {rss['end_mb']:.1f} MB "
            f"(max {rss['max_mb']:.1f})"
        )
        if "slope_mb_per_h" in rss:
            text += (
                f", after warm-up {rss['after_warmup_mb'][0]:.1f} -> "
                f"{rss['after_warmup_mb'][1]:.1f} MB, slope {rss['slope_mb_per_h']:+.2f} MB/h, "
                f"second half - first half {rss['half_difference_mb']:+.2f} MB"
            )
        lines.append(text)
        for key, label in (("cycle_ms", "cycle compute ms"), ("latency_ms", "scan->grid ms")):
            w = node.get(key)
            if w and w["start"] and w["end"]:
                lines.append(
                    f"    {label}: start p50 {w['start']['p50']:.2f} p99 {w['start']['p99']:.2f}"
                    f", end p50 {w['end']['p50']:.2f} p99 {w['end']['p99']:.2f} "
                    f"(n {w['all']['n']})"
                )
        problems = {k: v for k, v in node.get("log_problems", {}).items() if v}
        if problems:
            lines.append(f"    log lines (warnings are throttled): {problems}")
        if node.get("died"):
            lines.append("    DIED during the run")
    traced = (report.get("tracemalloc") or {}).get("last")
    if traced:
        last = traced[0]
        lines.append(
            f"  tracemalloc: {last['traced_mb']:.2f} MB traced {last['since_baseline_s']:.0f} s "
            "after the baseline; grew most:"
        )
        for item in last["top_growth"][:5]:
            lines.append(
                f"    {item['size_diff_kb']:+.1f} kB ({item['count_diff']:+d} blocks) "
                f"{item['where']}"
            )
    lines.append(f"  verdict: {report['verdict']}")
    return "\n".join(lines)


def verdict(report: Dict[str, Any]) -> str:
    """Whose failures they are, and whether anything grew."""
    node_bad = [
        name
        for name, node in report["nodes"].items()
        if node.get("log_problems", {}).get("exception") or node.get("died")
    ]
    parts = []
    failed = report["failed_goals"]
    if failed:
        policy = [g for g in failed if g["outcome"] in ("collision", "stall")]
        clean = [
            g
            for g in policy
            if not g["input_faults"] and (g["max_costmap_age_s"] or 0.0) <= COSTMAP_TIMEOUT_S
        ]
        parts.append(
            f"{len(failed)} failed goals: {len(clean)} collisions or stalls of the planner "
            f"with every input fresh, {len(policy) - len(clean)} with a stale or missing "
            f"input during the goal, {len(failed) - len(policy)} timeouts or other aborts"
        )
    parts.append(
        "nodes: " + (", ".join(node_bad) + " went wrong" if node_bad else "no exception, no death")
    )
    planner = report["nodes"].get("planner_node", {}).get("rss", {})
    if "slope_mb_per_h" in planner:
        parts.append(f"planner_node RSS slope after warm-up {planner['slope_mb_per_h']:+.2f} MB/h")
    return "; ".join(parts)


# ----------------------------------------------------------------------------------- ROS part


def rss_mb(pid: int) -> Optional[float]:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError):
        return None
    return None


class Monitor:
    """bringup's monitor hook: samples memory, listens to the graph, counts per goal."""

    def __init__(self, sample_every: float) -> None:
        self.sample_every = sample_every
        self.group = None
        self.lock = threading.Lock()
        self.rss: Dict[str, List[Tuple[float, float]]] = {}
        self.cycle_ms: List[Tuple[float, float]] = []
        self.costmap_age: List[Tuple[float, float]] = []
        self.cycle_sim: List[float] = []
        """Sim time of each cycle_stats message (the same order as cycle_ms)."""
        self.latency_ms: List[Tuple[float, float]] = []
        self.clock: List[Tuple[float, float]] = []
        self.cmd_stamps: List[float] = []
        self.speeds: List[Tuple[float, float]] = []
        """(sim t, |v|) from /odom."""
        self.contacts: List[Tuple[float, Tuple[str, ...]]] = []
        """(sim time, what the robot touched) of each /sim/collision message."""
        self.goals_done = 0
        self.started_wall = math.nan
        self.stopped_wall = math.nan
        self._scan_arrival: Dict[float, float] = {}
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._subs: List[Any] = []

    def start(self, group) -> None:
        import rospy
        from geometry_msgs.msg import Twist
        from map_msgs.msg import OccupancyGridUpdate
        from nav_msgs.msg import OccupancyGrid, Odometry
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import LaserScan
        from std_msgs.msg import Float64MultiArray

        from box2d_sim.msg import Collision

        self.group = group
        self.started_wall = time.monotonic()
        self._subs = [
            rospy.Subscriber(
                "/planner/cycle_stats", Float64MultiArray, self._on_stats, queue_size=100
            ),
            rospy.Subscriber("/scan", LaserScan, self._on_scan, queue_size=10, buff_size=2**24),
            rospy.Subscriber(
                "/move_base/local_costmap/costmap",
                OccupancyGrid,
                self._on_grid,
                queue_size=10,
                buff_size=2**24,
            ),
            rospy.Subscriber(
                "/move_base/local_costmap/costmap_updates",
                OccupancyGridUpdate,
                self._on_grid,
                queue_size=10,
                buff_size=2**24,
            ),
            rospy.Subscriber("/clock", Clock, self._on_clock, queue_size=100),
            rospy.Subscriber("/cmd_vel", Twist, self._on_cmd, queue_size=100),
            rospy.Subscriber("/odom", Odometry, self._on_odom, queue_size=100),
            rospy.Subscriber("/sim/collision", Collision, self._on_contact, queue_size=100),
        ]
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()

    def _on_stats(self, msg) -> None:
        import rospy

        now = time.monotonic()
        with self.lock:
            self.cycle_ms.append((now, float(msg.data[0])))
            self.costmap_age.append((now, float(msg.data[1])))
            self.cycle_sim.append(rospy.get_time())

    def during(self, t0: float, t1: float) -> Dict[str, Any]:
        """What the planner saw during one goal [t0, t1] (sim s): its cycles, the oldest
        costmap it used, its commands per sim second."""
        with self.lock:
            ages = [a for t, (_, a) in zip(self.cycle_sim, self.costmap_age) if t0 <= t <= t1]
            commands = sum(1 for t in self.cmd_stamps if t0 <= t <= t1)
            hit = sorted({name for t, names in self.contacts if t0 <= t <= t1 for name in names})
        return {
            "hit": hit,
            "cycles": len(ages),
            "max_costmap_age_s": max(ages) if ages else None,
            "command_rate_hz": commands / (t1 - t0) if t1 > t0 else None,
        }

    def _on_scan(self, msg) -> None:
        with self.lock:
            self._scan_arrival[msg.header.stamp.to_sec()] = time.monotonic()
            if len(self._scan_arrival) > 200:
                for key in sorted(self._scan_arrival)[:100]:
                    del self._scan_arrival[key]

    def _on_grid(self, msg) -> None:
        now = time.monotonic()
        with self.lock:
            seen = self._scan_arrival.pop(msg.header.stamp.to_sec(), None)
            if seen is not None:
                self.latency_ms.append((now, (now - seen) * 1000.0))

    def _on_clock(self, msg) -> None:
        with self.lock:
            self.clock.append((time.monotonic(), msg.clock.to_sec()))

    def _on_cmd(self, _msg) -> None:
        import rospy

        with self.lock:
            self.cmd_stamps.append(rospy.get_time())

    def _on_odom(self, msg) -> None:
        with self.lock:
            self.speeds.append((msg.header.stamp.to_sec(), abs(msg.twist.twist.linear.x)))

    def _on_contact(self, msg) -> None:
        with self.lock:
            self.contacts.append((msg.header.stamp.to_sec(), tuple(msg.hit)))

    def standing_at_first_contact(self, t0: float, t1: float) -> Optional[bool]:
        """Whether the robot stood still (|v| < 0.05 m/s over the 0.4 s before) when the
        first contact in [t0, t1] began (a person walked into it); None without contact."""
        with self.lock:
            first = next((t for t, _ in self.contacts if t0 <= t <= t1), None)
            if first is None:
                return None
            before = [v for t, v in self.speeds if first - 0.4 <= t <= first]
        return bool(before) and max(before) < 0.05

    def _sample(self) -> None:
        while True:
            now = time.monotonic()
            for process in list(self.group.processes):
                mb = rss_mb(process.pid)
                if mb is not None:
                    with self.lock:
                        self.rss.setdefault(process.name, []).append((now, mb))
            if self._stop.wait(self.sample_every):
                return

    def goal_done(self, result) -> None:
        self.goals_done += 1

    def stop(self) -> None:
        self.stopped_wall = time.monotonic()
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for sub in self._subs:
            sub.unregister()


def git_state() -> Tuple[str, List[str]]:
    """(HEAD's short hash, tracked files with uncommitted changes)."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=REPO_ROOT,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=REPO_ROOT,
            capture_output=True,
            text=True,
        ).stdout.splitlines()
    except (OSError, subprocess.CalledProcessError):
        return "unknown", []
    return head, [line[3:] for line in dirty]


def _repo_relative(path: Path) -> str:
    """A path for the record: relative to the repository, else only its name."""
    try:
        return str(path.resolve().relative_to(REPO_ROOT))
    except ValueError:
        return path.name


def _world_raster(world_file: Optional[str]):
    from box2d_sim.simulation import Simulation, SimulationConfig

    sim = Simulation(SimulationConfig(world_file=world_file or ""))
    grid, origin = sim.rasterize(0.05)
    pose = sim.robot_pose()
    return grid, origin, (float(pose[0]), float(pose[1])), sim.footprint_radius()


def build_report(
    args, monitor: Monitor, metrics: Dict[str, Any], wall_s: float, logs: Dict[str, str]
) -> Dict[str, Any]:
    goals = metrics.get("goals", [])
    outcomes = [outcome(g) for g in goals]
    counts = {k: outcomes.count(k) for k in ("success", "collision", "stall", "timeout", "aborted")}
    with_people = sum(
        1
        for g in goals
        if g["collisions"]
        and any(n.startswith(PERSON) for n in monitor.during(g["t_start"], g["t_end"])["hit"])
    )
    standing = sum(
        1
        for g in goals
        if g["collisions"] and monitor.standing_at_first_contact(g["t_start"], g["t_end"])
    )
    active_s = sum(g["time_s"] for g in goals)
    commands = 0
    for g in goals:
        t0, t1 = g.get("t_start"), g.get("t_end")
        if t0 is not None and t1 is not None:
            commands += sum(1 for t in monitor.cmd_stamps if t0 <= t <= t1)
    clock = monitor.clock
    sim_s = clock[-1][1] - clock[0][1] if len(clock) > 1 else 0.0
    clock_wall = clock[-1][0] - clock[0][0] if len(clock) > 1 else 0.0
    t0, t1 = monitor.started_wall, monitor.stopped_wall
    commit, uncommitted = args.git  # read when the run started
    faults = input_faults(logs.get("planner_node", ""))
    died = re.match(r"(\S+) exited with code", metrics.get("error") or "")
    nodes: Dict[str, Any] = {}
    for name in sorted(set(monitor.rss) | set(logs)):
        entry: Dict[str, Any] = {
            "rss": rss_growth(monitor.rss.get(name, [])),
            "rss_series": [[round(t - t0, 1), round(mb, 3)] for t, mb in monitor.rss.get(name, [])],
            "log_problems": log_problems(logs.get(name, "")),
            "died": bool(died and died.group(1) == name),
        }
        nodes[name] = entry
    if "planner_node" in nodes:
        nodes["planner_node"]["cycle_ms"] = windows(monitor.cycle_ms, t0, t1)
        nodes["planner_node"]["costmap_age_s"] = windows(monitor.costmap_age, t0, t1)
    if "costmap_node" in nodes:
        nodes["costmap_node"]["latency_ms"] = windows(monitor.latency_ms, t0, t1)
    report = {
        "command": "python tools/soak.py " + " ".join(shlex.quote(a) for a in args.argv),
        "commit": commit,
        "uncommitted": uncommitted,
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "settings": {
            "goals": args.goals,
            "seed": args.seed,
            "world": args.world or "box2d_sim default world (3 people)",
            "planner": args.planner,
            "real_time_factor": args.real_time_factor,
            "goal_timeout_s": args.goal_timeout,
            "tracemalloc": bool(args.tracemalloc),
        },
        "wall_s": wall_s,
        "sim_s": sim_s,
        "achieved_rtf": sim_s / clock_wall if clock_wall > 0 else 0.0,
        "command_rate_hz": commands / active_s if active_s > 0 else 0.0,
        "summary": {
            "goals": len(goals),
            **counts,
            "collisions_standing": standing,
            "collisions_with_people": with_people,
            "success_rate": counts["success"] / len(goals) if goals else 0.0,
        },
        "error": metrics.get("error"),
        "nodes": nodes,
        "failed_goals": [
            {
                "input_faults": sum(1 for t in faults if g["t_start"] <= t <= g["t_end"]),
                **monitor.during(g["t_start"], g["t_end"]),
                "index": g["index"],
                "goal": g["goal"],
                "outcome": o,
                "state": g["state"],
                "reason": g["reason"],
                "collisions": g["collisions"],
                "time_s": g["time_s"],
            }
            for g, o in zip(goals, outcomes)
            if o != "success"
        ],
        "output": _repo_relative(args.output),
    }
    report["verdict"] = verdict(report)
    return report


def parse_args(argv: List[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="tools/soak.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--goals", type=int, default=2000, help="goals to drive (default 2000)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the goal draw (default 0)")
    parser.add_argument("--world", help="world YAML (default: box2d_sim's default world)")
    parser.add_argument("--planner", default="d3qn", choices=["d3qn", "dwa", "vfh", "ppo"])
    parser.add_argument(
        "--real-time-factor",
        type=float,
        default=2.0,
        help="sim seconds per wall second (default 2)",
    )
    parser.add_argument(
        "--goal-timeout",
        type=float,
        default=120.0,
        help="sim seconds per goal (default 120: room for the recoveries)",
    )
    parser.add_argument(
        "--sample-every",
        type=float,
        default=10.0,
        help="wall seconds between RSS samples (default 10)",
    )
    parser.add_argument("--output", help="bringup's output folder (default output/soak-DATE)")
    parser.add_argument(
        "--record",
        help="write the JSON record here (and .txt beside it); "
        "default: soak.json in the output folder",
    )
    parser.add_argument("--bag", action="store_true", help="also record run.bag (large)")
    parser.add_argument(
        "--tracemalloc",
        action="store_true",
        help="run planner_node under tools/traced_node.py (diagnosis)",
    )
    args = parser.parse_args(argv)
    if args.goals < 1:
        parser.error(f"--goals must be >= 1, got {args.goals}")
    if not (math.isfinite(args.real_time_factor) and args.real_time_factor > 0):
        parser.error(f"--real-time-factor must be > 0, got {args.real_time_factor}")
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    args.output = Path(args.output or REPO_ROOT / "output" / f"soak-{stamp}").resolve()
    args.record = Path(args.record).resolve() if args.record else args.output / "soak.json"
    args.argv = argv
    return args


def main(argv: Optional[List[str]] = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    args.git = git_state()
    from drl_local_planner import bringup

    grid, origin, start, radius = _world_raster(args.world)
    goals = soak_goals(grid, 0.05, origin, start, args.goals, args.seed, robot_radius=radius)
    bringup_argv = [
        "--goals",
        " ".join(f"{x:g},{y:g}" for x, y in goals),
        "--planner",
        args.planner,
        "--real-time-factor",
        str(args.real_time_factor),
        "--goal-timeout",
        str(args.goal_timeout),
        "--output",
        str(args.output),
    ]
    if args.world:
        bringup_argv += ["--world", args.world]
    if not args.bag:
        bringup_argv.append("--no-bag")
    if args.tracemalloc:
        traced = [
            sys.executable,
            str(REPO_ROOT / "tools" / "traced_node.py"),
            "--out",
            str(args.output / "tracemalloc.jsonl"),
            "--",
            f"_planner:={args.planner}",
        ]
        bringup_argv += ["--planner-command", " ".join(shlex.quote(a) for a in traced)]
    monitor = Monitor(args.sample_every)
    started = time.monotonic()
    code = bringup.main(bringup_argv, monitor=monitor)
    wall_s = time.monotonic() - started
    metrics_path = args.output / "metrics.json"
    if not metrics_path.is_file():
        print(f"soak: bringup wrote no metrics (exit {code})", file=sys.stderr)
        return code or 1
    metrics = json.loads(metrics_path.read_text())
    logs_dir = args.output / "logs"
    logs = {p.stem: p.read_text(errors="replace") for p in logs_dir.glob("*.log")}
    report = build_report(args, monitor, metrics, wall_s, logs)
    traced = args.output / "tracemalloc.jsonl"
    if traced.is_file():
        records = [json.loads(line) for line in traced.read_text().splitlines() if line]
        report["tracemalloc"] = {
            "records": len(records),
            "first": records[:1],
            "last": records[-1:],
        }
    args.record.parent.mkdir(parents=True, exist_ok=True)
    args.record.write_text(json.dumps(report, indent=1) + "\n")
    text = format_report(report)
    args.record.with_suffix(".txt").write_text(text + "\n")
    print(text)
    print(f"soak: record {args.record}")
    return code


if __name__ == "__main__":
    sys.exit(main())
