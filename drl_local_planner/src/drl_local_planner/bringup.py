"""`rosrun drl_local_planner bringup`: the whole navigation graph without roslaunch.

One command starts a private rosmaster (or uses `--master-uri`), the simulator, the costmap
node, the planner node and `rosbag record`, each in its own process group with its log in
the output folder; waits until the `move_base` action server, `/map` and `/scan` are there;
sends the goals one by one through actionlib with a sim-time timeout per goal; and writes
`run.bag`, `metrics.json` and `trajectory.png`. Everything is stopped in reverse start order
(SIGINT, wait, SIGKILL leftovers; the master last) on success, failure and Ctrl-C.
`--rviz` adds rviz with the shipped layout (rviz/drl_local_planner.rviz) to the processes.

The metrics and the plot are pure functions of numpy arrays (top half of this module), so
they are tested without ROS; rospy and the message packages are imported only by `run()`.

A goal counts as a success when the planner reports SUCCEEDED and the simulator reported no
collision while it was active (as in the BARN challenge); the per-goal line says both.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import math
import os
import shlex
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import yaml

from box2d_sim.pose2d import quaternion_from_yaw
from drl_local_planner.processes import ManagedProcess, ProcessGroup, free_port, wait_for_master
from drl_local_planner.run_metrics import (
    GOAL_STATUS_NAMES,
    goal_success,
    path_length,
    summarize_goals,
)

__all__ = [
    "RECORDED_TOPICS",
    "BringupError",
    "GoalResult",
    "GoalsError",
    "build_parser",
    "count_collision_events",
    "default_goals_file",
    "default_rviz_config",
    "draw_trajectory_png",
    "format_goal_line",
    "format_summary",
    "goal_result_from_arrays",
    "goal_yaws",
    "load_goals_file",
    "main",
    "parse_goals",
    "path_length",
    "summarize",
]

Goal = Tuple[float, float]

RECORDED_TOPICS = (
    "/scan",
    "/odom",
    "/tf",
    "/tf_static",
    "/cmd_vel",
    "/clock",
    "/map",
    "/sim/ground_truth",
    "/sim/collision",
    "/move_base/goal",
    "/move_base/cancel",
    "/move_base/result",
    "/move_base/feedback",
    "/move_base/status",
    "/move_base/local_costmap/costmap",
    "/move_base/local_costmap/costmap_updates",
    "/move_base_simple/goal",
    "/planner/global_plan",
    "/planner/local_goal",
)
"""What `rosbag record` writes: an explicit list, so markers and images stay out of the bag."""

SETTLE_S = 1.0
"""Sim seconds between "graph up" and the first goal (a fresh tf listener is empty)."""
COLLISION_GAP_S = 0.5
"""Collision messages closer than this (sim s) belong to one contact (one per control period)."""


class BringupError(Exception):
    """A setup failure with a message for the user (missing node, no master, timeout)."""


class GoalsError(ValueError):
    """A goal list that cannot be parsed; the message names the bad entry."""


# --------------------------------------------------------------------------- pure helpers


def _goal_from_pair(values: Sequence[Any], where: str) -> Goal:
    if len(values) != 2:
        raise GoalsError(f"{where}: expected x,y, got {len(values)} numbers")
    try:
        x, y = float(values[0]), float(values[1])
    except (TypeError, ValueError):
        raise GoalsError(f"{where}: not a number in {list(values)!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise GoalsError(f"{where}: goal must be finite, got ({x}, {y})")
    return x, y


def parse_goals(text: str) -> List[Goal]:
    """`"x,y x,y ..."` (spaces or semicolons between goals) -> [(x, y), ...]."""
    entries = text.replace(";", " ").split()
    if not entries:
        raise GoalsError("--goals: no goals given (expected e.g. '2,1 3.5,2')")
    return [
        _goal_from_pair(entry.split(","), f"--goals entry {i + 1} {entry!r}")
        for i, entry in enumerate(entries)
    ]


def load_goals_file(path: Union[str, Path]) -> List[Goal]:
    """A YAML file `{frame: map, goals: [[x, y], ...]}` -> [(x, y), ...]."""
    try:
        with open(path) as stream:
            data = yaml.safe_load(stream)
    except OSError as err:
        raise GoalsError(f"{path}: cannot read goals file ({err.strerror})") from None
    except yaml.YAMLError as err:
        raise GoalsError(f"{path}: not valid YAML ({err})") from None
    if not isinstance(data, dict) or "goals" not in data:
        raise GoalsError(f"{path}: expected a mapping with a 'goals' list")
    unknown = sorted(set(data) - {"frame", "goals"})
    if unknown:
        raise GoalsError(f"{path}: unknown key(s) {', '.join(unknown)}")
    if data.get("frame", "map") != "map":
        raise GoalsError(f"{path}: frame must be 'map', got {data['frame']!r}")
    goals = data["goals"]
    if not isinstance(goals, list) or not goals:
        raise GoalsError(f"{path}: 'goals' must be a non-empty list of [x, y]")
    out = []
    for i, entry in enumerate(goals):
        if not isinstance(entry, (list, tuple)):
            raise GoalsError(f"{path}: goal {i + 1} must be [x, y], got {entry!r}")
        out.append(_goal_from_pair(entry, f"{path}: goal {i + 1}"))
    return out


def default_goals_file() -> Path:
    """The shipped tour of the default world: drl_local_planner/config/demo_goals.yaml."""
    here = Path(__file__).resolve().parents[2] / "config" / "demo_goals.yaml"
    if here.is_file():
        return here
    import rospkg  # only when installed somewhere the source layout does not hold

    return Path(rospkg.RosPack().get_path("drl_local_planner")) / "config" / "demo_goals.yaml"


def default_rviz_config() -> Path:
    """The shipped rviz layout: drl_local_planner/rviz/drl_local_planner.rviz."""
    here = Path(__file__).resolve().parents[2] / "rviz" / "drl_local_planner.rviz"
    if here.is_file():
        return here
    import rospkg  # only when installed somewhere the source layout does not hold

    return Path(rospkg.RosPack().get_path("drl_local_planner")) / "rviz" / "drl_local_planner.rviz"


def goal_yaws(start: Goal, goals: Sequence[Goal]) -> List[float]:
    """Heading of each goal: the direction from the previous goal (or the start) to it."""
    yaws = []
    previous = start
    for goal in goals:
        dx, dy = goal[0] - previous[0], goal[1] - previous[1]
        yaws.append(math.atan2(dy, dx) if math.hypot(dx, dy) > 1e-9 else 0.0)
        previous = goal
    return yaws


def count_collision_events(times: np.ndarray, gap: float = COLLISION_GAP_S) -> int:
    """Contacts in a series of collision-message times: a new one after a pause > gap."""
    t = np.sort(np.asarray(times, dtype=float).ravel())
    if t.size == 0:
        return 0
    return int(1 + np.count_nonzero(np.diff(t) > gap))


@dataclass
class GoalResult:
    """What happened to one goal (times in sim seconds)."""

    index: int
    goal: Goal
    state: str
    """Terminal action state (SUCCEEDED, ABORTED, PREEMPTED, REJECTED, ...) or TIMEOUT."""
    time_s: float
    path_length_m: float
    collisions: int
    reason: str = ""
    final_distance_m: float = float("nan")
    collision_points: List[Tuple[float, float]] = field(default_factory=list)
    t_start: float = float("nan")
    """Sim time the goal was sent; t_end: when it ended (result or timeout)."""
    t_end: float = float("nan")

    @property
    def reached(self) -> bool:
        return self.state == "SUCCEEDED"

    @property
    def success(self) -> bool:
        return goal_success(self.reached, self.collisions, self.state == "TIMEOUT")

    @property
    def outcome(self) -> str:
        return self.state + (" COLLISION-seen" if self.collisions else "")

    def to_dict(self) -> Dict[str, Any]:
        return {
            "index": self.index,
            "goal": [self.goal[0], self.goal[1]],
            "state": self.state,
            "outcome": self.outcome,
            "success": self.success,
            "time_s": self.time_s,
            "path_length_m": self.path_length_m,
            "collisions": self.collisions,
            "final_distance_m": _json_float(self.final_distance_m),
            "reason": self.reason,
            "collision_points": [list(p) for p in self.collision_points],
            "t_start": _json_float(self.t_start),
            "t_end": _json_float(self.t_end),
        }


def _json_float(value: float) -> Optional[float]:
    return value if math.isfinite(value) else None


def goal_result_from_arrays(
    index: int,
    goal: Goal,
    state: str,
    t_start: float,
    t_end: float,
    traj_t: np.ndarray,
    traj_xy: np.ndarray,
    collision_t: np.ndarray,
    collision_xy: np.ndarray,
    reason: str = "",
) -> GoalResult:
    """Metrics of one goal from the whole run's ground truth and collision arrays.

    `collision_t` / `collision_xy`: one row per contact point (a message without points is
    one row of NaN coordinates); contacts closer than COLLISION_GAP_S count as one.
    """
    traj_t = np.asarray(traj_t, dtype=float).ravel()
    traj_xy = np.asarray(traj_xy, dtype=float).reshape(-1, 2)
    collision_t = np.asarray(collision_t, dtype=float).ravel()
    collision_xy = np.asarray(collision_xy, dtype=float).reshape(-1, 2)
    inside = (traj_t >= t_start) & (traj_t <= t_end)
    segment = traj_xy[inside]
    hits = (collision_t >= t_start) & (collision_t <= t_end)
    final = float("nan")
    if segment.shape[0]:
        final = math.hypot(segment[-1, 0] - goal[0], segment[-1, 1] - goal[1])
    return GoalResult(
        index=index,
        goal=(float(goal[0]), float(goal[1])),
        state=state,
        time_s=float(t_end - t_start),
        path_length_m=path_length(segment),
        collisions=count_collision_events(collision_t[hits]),
        reason=reason,
        final_distance_m=final,
        collision_points=[
            (float(x), float(y)) for x, y in collision_xy[hits] if math.isfinite(x + y)
        ],
        t_start=float(t_start),
        t_end=float(t_end),
    )


def summarize(results: Sequence[GoalResult]) -> Dict[str, Any]:
    """Totals over the goals (run_metrics.summarize_goals), plus reached and timeouts."""
    summary = summarize_goals(results)
    summary["reached"] = sum(r.reached for r in results)
    summary["timeouts"] = sum(r.state == "TIMEOUT" for r in results)
    return summary


def format_goal_line(result: GoalResult, total: int) -> str:
    return (
        f"goal {result.index + 1}/{total} ({result.goal[0]:.2f}, {result.goal[1]:.2f}): "
        f"{result.outcome}  time {result.time_s:.1f} s  path {result.path_length_m:.2f} m  "
        f"collisions {result.collisions}  reason: {result.reason!r}"
    )


def format_summary(summary: Dict[str, Any]) -> str:
    mean = summary["mean_time_s"]
    mean_text = "n/a" if mean is None else f"{mean:.1f} s"
    return (
        f"summary: {summary['successes']}/{summary['goals']} goals succeeded "
        f"({summary['reached']} reached), mean time {mean_text}, "
        f"total path {summary['total_path_m']:.2f} m, {summary['collisions']} collisions"
    )


LEGEND_GOALS = 10
"""Most goals the trajectory legend lists one by one."""


def draw_trajectory_png(
    path: Union[str, Path],
    segments: Sequence[np.ndarray],
    goals: Sequence[Goal],
    start: Optional[Goal] = None,
    grid: Optional[np.ndarray] = None,
    resolution: float = 0.05,
    origin: Goal = (0.0, 0.0),
    collision_xy: Optional[np.ndarray] = None,
    title: str = "",
) -> None:
    """The map (OccupancyGrid values, row 0 at `origin`), one trajectory colour per goal,
    start and goal markers and collision points, written as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 8), dpi=100)
    try:
        if grid is not None and grid.size:
            g = np.asarray(grid, dtype=float)
            image = np.where(g < 0, 0.75, 1.0 - np.clip(g, 0, 100) / 100.0)
            h, w = g.shape
            extent = (origin[0], origin[0] + w * resolution, origin[1], origin[1] + h * resolution)
            ax.imshow(image, cmap="gray", vmin=0.0, vmax=1.0, origin="lower", extent=extent)
        count = max(len(segments), len(goals))
        # Up to LEGEND_GOALS goals: one legend row each. More (a soak): one colour per goal
        # along a colour bar, so the legend stays three rows whatever the tour.
        per_goal = count <= LEGEND_GOALS
        if per_goal:
            tab10 = plt.get_cmap("tab10")

            def colours(i):
                return tab10(i % 10)
        else:
            ramp = plt.get_cmap("viridis")

            def colours(i):
                return ramp(i / max(count - 1, 1))

        for i, segment in enumerate(segments):
            seg = np.asarray(segment, dtype=float).reshape(-1, 2)
            if seg.shape[0]:
                label = f"goal {i + 1}" if per_goal else None
                ax.plot(seg[:, 0], seg[:, 1], "-", color=colours(i), lw=2, label=label)
        for i, (gx, gy) in enumerate(goals):
            ax.plot(gx, gy, "*", ms=16 if per_goal else 9, color=colours(i), markeredgecolor="k")
            if per_goal:
                ax.annotate(str(i + 1), (gx, gy), textcoords="offset points", xytext=(7, 7))
        if not per_goal:
            scale = matplotlib.cm.ScalarMappable(
                norm=matplotlib.colors.Normalize(vmin=1, vmax=count), cmap=ramp
            )
            fig.colorbar(scale, ax=ax, fraction=0.04, pad=0.02, label="goal number")
        if start is not None:
            ax.plot(start[0], start[1], "o", ms=10, color="limegreen", markeredgecolor="k",
                    label="start")  # fmt: skip
        if collision_xy is not None and np.asarray(collision_xy).size:
            pts = np.asarray(collision_xy, dtype=float).reshape(-1, 2)
            ax.plot(pts[:, 0], pts[:, 1], "x", ms=9, mew=2, color="red", label="collision")
        ax.plot([], [], "*", ms=12, color="grey", markeredgecolor="k", label="goals")
        ax.set_aspect("equal")
        ax.set_xlabel("x [m] (map)")
        ax.set_ylabel("y [m] (map)")
        ax.set_title(title, fontsize=9)
        ax.legend(loc="upper right", fontsize=8, framealpha=0.8)
        fig.tight_layout()
        fig.savefig(str(path))
    finally:
        plt.close(fig)


# --------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rosrun drl_local_planner bringup",
        description="Start the simulator, costmap, DRL planner and a bag recorder without "
        "roslaunch, drive a goal tour and write run.bag, metrics.json and trajectory.png.",
    )
    parser.add_argument(
        "--master-uri",
        help="use this running ROS master (default: start rosmaster --core on a free port)",
    )
    parser.add_argument("--world", help="world YAML for sim_node (default: the sim's default)")
    parser.add_argument(
        "--goals",
        help='goals in the map frame, "x,y x,y ..." (default: config/demo_goals.yaml)',
    )
    parser.add_argument(
        "--start",
        help='robot start "x,y,yaw" in the world frame (default: the world file\'s pose)',
    )
    parser.add_argument(
        "--planner",
        default="d3qn",
        choices=["d3qn", "dwa", "vfh", "ppo"],
        help="the local planner planner_node hosts (_planner:=...; default d3qn)",
    )
    parser.add_argument("--model", help="checkpoint for planner_node (_model:=PATH)")
    parser.add_argument(
        "--goal-timeout", type=float, default=60.0, help="sim seconds per goal (default 60)"
    )
    parser.add_argument(
        "--real-time-factor",
        type=float,
        default=1.0,
        help="sim seconds per wall second, > 0 (default 1.0); 0 is refused: the free-running "
        "sim then outruns the planner",
    )
    parser.add_argument(
        "--output", help="output folder (default: output/bringup-YYYYmmdd-HHMMSS here)"
    )
    parser.add_argument("--no-bag", action="store_true", help="do not record run.bag")
    parser.add_argument(
        "--rviz", action="store_true", help="also start rviz with rviz/drl_local_planner.rviz"
    )
    parser.add_argument(
        "--setup-timeout",
        type=float,
        default=60.0,
        help="wall seconds to wait for the graph to come up (default 60)",
    )
    # For tests: replace a node by any command (`none` leaves it out).
    parser.add_argument("--planner-command", help=argparse.SUPPRESS)
    parser.add_argument("--costmap-command", help=argparse.SUPPRESS)
    return parser


@dataclass
class _Options:
    master_uri: Optional[str]
    world: Optional[Path]
    goals: List[Goal]
    start: Optional[List[float]]
    planner: str
    model: Optional[Path]
    goal_timeout: float
    real_time_factor: float
    output: Path
    bag: bool
    rviz: bool
    setup_timeout: float
    planner_command: Optional[List[str]]
    costmap_command: Optional[List[str]]
    monitor: Any = None
    """Told when the graph is up (`start(group)`), after each goal (`goal_done(result)`) and
    at the end (`stop()`), in the rospy process that drives the goals (tools/soak.py)."""


def _parse_options(argv: List[str]) -> _Options:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        goals = parse_goals(args.goals) if args.goals is not None else None
        if goals is None:
            goals = load_goals_file(default_goals_file())
    except GoalsError as err:
        parser.error(str(err))
    if not (math.isfinite(args.goal_timeout) and args.goal_timeout > 0):
        parser.error(f"--goal-timeout must be > 0, got {args.goal_timeout}")
    if args.real_time_factor == 0:
        parser.error(
            "--real-time-factor 0 is refused: a free-running sim as fast as possible outruns "
            "the planner (it reached 0 of 5 goals with 4 collisions), so the run would not be "
            "the robot's. Give a factor > 0 (e.g. 2), or score faster than real time with "
            "`python -m training.evaluate --suite ...`, which runs the node's decision path "
            "in lock-step"
        )
    if not (math.isfinite(args.real_time_factor) and args.real_time_factor > 0):
        parser.error(f"--real-time-factor must be > 0, got {args.real_time_factor}")
    start = None
    if args.start is not None:
        try:
            start = [float(v) for v in args.start.split(",")]
        except ValueError:
            start = []
        if len(start) != 3 or not all(math.isfinite(v) for v in start):
            parser.error(f'--start must be "x,y,yaw" (three finite numbers), got {args.start!r}')
        if not args.world:
            parser.error("--start needs --world (generated worlds pick their own start)")
    world = Path(args.world).resolve() if args.world else None
    if world is not None and not world.is_file():
        parser.error(f"--world: no such file {args.world}")
    model = Path(args.model).resolve() if args.model else None
    if model is not None and not model.exists():
        parser.error(f"--model: no such file {args.model}")
    if args.output:
        output = Path(args.output).resolve()
    else:
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        output = Path.cwd() / "output" / f"bringup-{stamp}"
        suffix = 1
        while output.exists():
            suffix += 1
            output = Path.cwd() / "output" / f"bringup-{stamp}-{suffix}"

    def command(text: Optional[str]) -> Optional[List[str]]:
        return None if text is None else shlex.split(text)

    return _Options(
        master_uri=args.master_uri,
        world=world,
        goals=goals,
        start=start,
        planner=args.planner,
        model=model,
        goal_timeout=args.goal_timeout,
        real_time_factor=args.real_time_factor,
        output=output,
        bag=not args.no_bag,
        rviz=args.rviz,
        setup_timeout=args.setup_timeout,
        planner_command=command(args.planner_command),
        costmap_command=command(args.costmap_command),
    )


# --------------------------------------------------------------------------- the ROS run


class _Interrupted(Exception):
    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class _RunError(Exception):
    """The graph broke while goals were running (a node died, the clock stopped)."""


class _Observer:
    """This process's subscriptions: ground truth, collisions, map, scan and clock."""

    def __init__(self) -> None:
        import rospy
        from nav_msgs.msg import OccupancyGrid, Odometry
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import LaserScan

        from box2d_sim.msg import Collision

        self.lock = threading.Lock()
        self.traj: List[Tuple[float, float, float]] = []
        self.collisions: List[Tuple[float, float, float]] = []
        self.map_msg = None
        self.scan_seen = False
        self.clock_seen = False
        self._subs = [
            rospy.Subscriber("/sim/ground_truth", Odometry, self._on_truth, queue_size=100),
            rospy.Subscriber("/sim/collision", Collision, self._on_collision, queue_size=100),
            rospy.Subscriber("/map", OccupancyGrid, self._on_map, queue_size=1),
            rospy.Subscriber("/scan", LaserScan, self._on_scan, queue_size=1, buff_size=2**24),
            rospy.Subscriber("/clock", Clock, self._on_clock, queue_size=1),
        ]

    def _on_truth(self, msg) -> None:
        p = msg.pose.pose.position
        with self.lock:
            self.traj.append((msg.header.stamp.to_sec(), p.x, p.y))

    def _on_collision(self, msg) -> None:
        t = msg.header.stamp.to_sec()
        with self.lock:
            self.collisions.extend((t, p.x, p.y) for p in msg.points)
            if not msg.points:
                self.collisions.append((t, math.nan, math.nan))

    def _on_map(self, msg) -> None:
        self.map_msg = msg

    def _on_scan(self, _msg) -> None:
        self.scan_seen = True

    def _on_clock(self, _msg) -> None:
        self.clock_seen = True

    def arrays(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(traj_t, traj_xy, collision_t, collision_xy), collisions one row per point."""
        with self.lock:
            traj = np.array(self.traj, dtype=float).reshape(-1, 3)
            points = np.array(self.collisions, dtype=float).reshape(-1, 3)
        return traj[:, 0], traj[:, 1:], points[:, 0], points[:, 1:]

    def last_position(self) -> Optional[Goal]:
        with self.lock:
            return (self.traj[-1][1], self.traj[-1][2]) if self.traj else None

    def close(self) -> None:
        for sub in self._subs:
            sub.unregister()


def _child_env(master_uri: str, output: Path, own_master: bool) -> Dict[str, str]:
    env = dict(os.environ)
    env.update(
        ROS_MASTER_URI=master_uri,
        ROS_LOG_DIR=str(output / "ros_logs"),
        PYTHONUNBUFFERED="1",
    )
    if own_master and not env.get("ROS_IP") and not env.get("ROS_HOSTNAME"):
        env["ROS_IP"] = "127.0.0.1"
    # Node scripts run from the source tree start with `/usr/bin/env python3`: make that the
    # interpreter running bringup (the project's venv), not whichever python3 PATH finds.
    if sys.prefix != sys.base_prefix:
        bindir = os.path.dirname(sys.executable)
        env["PATH"] = bindir + os.pathsep + env.get("PATH", "")
    return env


def _check_alive(group: ProcessGroup, during: str) -> None:
    dead = group.dead()
    if dead:
        p = dead[0]
        raise _RunError(
            f"{p.name} exited with code {p.returncode()} {during}; log {p.log_path}:\n"
            f"{p.log_tail()}"
        )


def _wait_ready(
    group: ProcessGroup, observer: _Observer, client, bag: bool, timeout: float
) -> None:
    """Block until the graph can take goals; BringupError naming what is still missing."""
    import rosgraph

    master = rosgraph.Master("/bringup_probe")
    deadline = time.monotonic() + timeout
    while True:
        try:
            _check_alive(group, "during start-up")
        except _RunError as err:
            raise BringupError(str(err)) from None
        ac = client.action_client
        missing = []
        if not observer.clock_seen:
            missing.append("/clock (sim_node)")
        if observer.map_msg is None:
            missing.append("/map (sim_node)")
        if not observer.scan_seen:
            missing.append("/scan (sim_node)")
        if not observer.traj:
            missing.append("/sim/ground_truth (sim_node)")
        # The parts of SimpleActionClient.wait_for_server that need no running clock.
        if not (
            ac.last_status_msg is not None
            and ac.pub_goal.get_num_connections() > 0
            and ac.pub_cancel.get_num_connections() > 0
            and ac.result_sub.get_num_connections() > 0
        ):
            missing.append("move_base action server (planner_node)")
        if bag and not _has_subscriber(master, "/odom", "/bringup_record"):
            missing.append("rosbag record subscribed to /odom")
        if not missing:
            return
        if time.monotonic() > deadline:
            raise BringupError(
                f"after {timeout:.0f} s still missing: {', '.join(missing)} "
                f"(node logs in {group.log_dir})"
            )
        time.sleep(0.1)


def _has_subscriber(master, topic: str, node: str) -> bool:
    try:
        _, subscribers, _ = master.getSystemState()
    except Exception:
        return False
    return any(name == topic and node in nodes for name, nodes in subscribers)


def _settle(group: ProcessGroup, seconds: float) -> None:
    """Let `seconds` of sim time pass, so the nodes' tf buffers hold map -> base_link."""
    import rospy

    end = rospy.get_rostime().to_sec() + seconds
    wall_end = time.monotonic() + 15.0
    while rospy.get_rostime().to_sec() < end and time.monotonic() < wall_end:
        try:
            _check_alive(group, "during start-up")
        except _RunError as err:
            raise BringupError(str(err)) from None
        time.sleep(0.02)


def _planner_params() -> Dict[str, Any]:
    """`model_trained` and `model` of the node serving move_base, where it set them."""
    import rosgraph
    import rospy

    info: Dict[str, Any] = {}
    try:
        publishers, _, _ = rosgraph.Master("/bringup_probe").getSystemState()
        nodes = next((n for t, n in publishers if t == "/move_base/status"), [])
    except Exception:
        nodes = []
    for node in nodes:
        for key in ("model_trained", "model"):
            with contextlib.suppress(Exception):
                if rospy.has_param(f"{node}/{key}"):
                    info[key] = rospy.get_param(f"{node}/{key}")
        info["node"] = node
    return info


def _send_goal(client, goal: Goal, yaw: float, timeout: float, group: ProcessGroup):
    """One goal to its end or its timeout: (state, t_start, t_end, reason) in sim time."""
    import actionlib
    import rospy
    from move_base_msgs.msg import MoveBaseGoal

    msg = MoveBaseGoal()
    msg.target_pose.header.frame_id = "map"
    msg.target_pose.header.stamp = rospy.get_rostime()
    msg.target_pose.pose.position.x = goal[0]
    msg.target_pose.pose.position.y = goal[1]
    q = msg.target_pose.pose.orientation
    q.x, q.y, q.z, q.w = quaternion_from_yaw(yaw)
    t_start = rospy.get_rostime().to_sec()
    client.send_goal(msg)
    last_clock, last_change = t_start, time.monotonic()
    while True:
        now = rospy.get_rostime().to_sec()
        if client.simple_state == actionlib.SimpleGoalState.DONE:
            state = GOAL_STATUS_NAMES.get(client.get_state(), str(client.get_state()))
            return state, t_start, now, client.get_goal_status_text()
        if now - t_start >= timeout:
            client.cancel_goal()
            end = time.monotonic() + 5.0
            while client.simple_state != actionlib.SimpleGoalState.DONE:
                if time.monotonic() > end:
                    break
                time.sleep(0.02)
            text = client.get_goal_status_text()
            reason = f"no result within {timeout:g} s, cancelled" + (f" ({text})" if text else "")
            return "TIMEOUT", t_start, now, reason
        if now != last_clock:
            last_clock, last_change = now, time.monotonic()
        elif time.monotonic() - last_change > 15.0:
            raise _RunError("the sim clock stopped advancing for 15 s (see sim_node.log)")
        _check_alive(group, "while driving")
        time.sleep(0.01)


def _start_nodes(group: ProcessGroup, opts: _Options) -> None:
    sim = ["rosrun", "box2d_sim", "sim_node", f"_real_time_factor:={opts.real_time_factor}"]
    if opts.world is not None:
        sim.append(f"_world_file:={opts.world}")
    if opts.start is not None:
        sim.append(f"_start_pose:=[{', '.join(repr(v) for v in opts.start)}]")
    group.start("sim_node", sim)
    costmap = opts.costmap_command or ["rosrun", "drl_local_planner", "costmap_node"]
    if costmap != ["none"]:
        group.start("costmap_node", costmap)
    planner = opts.planner_command or ["rosrun", "drl_local_planner", "planner_node"]
    if opts.planner_command is None:
        planner.append(f"_planner:={opts.planner}")
        if opts.model is not None:
            planner.append(f"_model:={opts.model}")
    group.start("planner_node", planner)
    if opts.bag:
        bag = ["rosbag", "record", "-O", str(opts.output / "run.bag"), *RECORDED_TOPICS]
        group.start("rosbag_record", [*bag, "__name:=bringup_record"])
    if opts.rviz:
        group.start("rviz", ["rviz", "-d", str(default_rviz_config()), "__name:=bringup_rviz"])


def _drive(opts: _Options, group: ProcessGroup) -> Dict[str, Any]:
    """The rospy part: wait for the graph, send the goals, collect what happened."""
    import rospy
    from move_base_msgs.msg import MoveBaseAction

    rospy.init_node("bringup", argv=["bringup"], anonymous=True, disable_signals=True)
    observer = _Observer()
    from drl_local_planner.planner_node import QuietSimpleActionClient

    # A replaced goal's late status is not an error (the stock client logs one per goal).
    client = QuietSimpleActionClient("move_base", MoveBaseAction)
    run: Dict[str, Any] = {"results": [], "error": None, "observer": observer, "planner": {}}
    try:
        _wait_ready(group, observer, client, opts.bag, opts.setup_timeout)
        run["planner"] = _planner_params()
        if run["planner"].get("model_trained") is False:
            print(
                f"bringup: WARNING: the planner's model {run['planner'].get('model')} is "
                "UNTRAINED (random weights): expect no goal to be reached",
                flush=True,
            )
        _settle(group, SETTLE_S)
        if opts.monitor is not None:
            opts.monitor.start(group)
        start = observer.last_position() or (1.0, 1.0)
        run["start"] = start
        yaws = goal_yaws(start, opts.goals)
        print(f"bringup: graph up, {len(opts.goals)} goal(s), timeout {opts.goal_timeout:g} sim s")
        for i, (goal, yaw) in enumerate(zip(opts.goals, yaws)):
            try:
                state, t0, t1, reason = _send_goal(client, goal, yaw, opts.goal_timeout, group)
            except _RunError as err:
                run["error"] = str(err)
                break
            result = goal_result_from_arrays(
                i, goal, state, t0, t1, *observer.arrays(), reason=reason
            )
            run["results"].append(result)
            print(format_goal_line(result, len(opts.goals)), flush=True)
            if opts.monitor is not None:
                opts.monitor.goal_done(result)
    finally:
        if opts.monitor is not None:
            opts.monitor.stop()
        with contextlib.suppress(Exception):
            client.cancel_all_goals()
        observer.close()
        rospy.signal_shutdown("bringup done")
    return run


def _write_outputs(opts: _Options, run: Dict[str, Any], master_uri: str) -> Dict[str, Any]:
    results: List[GoalResult] = run["results"]
    summary = summarize(results)
    observer: _Observer = run["observer"]
    traj_t, traj_xy, _, coll_xy = observer.arrays()
    planner = run.get("planner", {})
    metrics = {
        "goals": [r.to_dict() for r in results],
        "summary": summary,
        "model": {
            "path": str(opts.model) if opts.model else planner.get("model"),
            "trained": planner.get("model_trained"),
            "planner_node": planner.get("node"),
        },
        "world": str(opts.world) if opts.world else "box2d_sim default",
        "goal_timeout_s": opts.goal_timeout,
        "real_time_factor": opts.real_time_factor,
        "master_uri": master_uri,
        "bag": "run.bag" if opts.bag else None,
        "error": run.get("error"),
    }
    (opts.output / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    segments = [traj_xy[(traj_t >= r.t_start) & (traj_t <= r.t_end)] for r in results]
    grid, resolution, origin = None, 0.05, (0.0, 0.0)
    msg = observer.map_msg
    if msg is not None and msg.info.width * msg.info.height == len(msg.data):
        grid = np.asarray(msg.data, dtype=np.int16).reshape(msg.info.height, msg.info.width)
        resolution = msg.info.resolution
        origin = (msg.info.origin.position.x, msg.info.origin.position.y)
    collisions = coll_xy[np.isfinite(coll_xy).all(axis=1)]
    draw_trajectory_png(
        opts.output / "trajectory.png",
        segments,
        opts.goals,
        start=run.get("start"),
        grid=grid,
        resolution=resolution,
        origin=origin,
        collision_xy=collisions,
        title=format_summary(summary).replace("summary: ", "", 1)
        + ("  [UNTRAINED model]" if planner.get("model_trained") is False else ""),
    )
    return summary


def run(opts: _Options) -> int:
    opts.output.mkdir(parents=True, exist_ok=True)
    own_master = opts.master_uri is None
    master_uri = opts.master_uri or f"http://127.0.0.1:{free_port()}/"
    env = _child_env(master_uri, opts.output, own_master)
    os.environ.update({k: env[k] for k in ("ROS_MASTER_URI", "ROS_LOG_DIR")})
    if "ROS_IP" in env:
        os.environ["ROS_IP"] = env["ROS_IP"]
    group = ProcessGroup(opts.output / "logs", env)
    master: Optional[ManagedProcess] = None
    print(f"bringup: output {opts.output}")
    stopping = False

    def on_signal(signum, _frame):
        if not stopping:
            raise _Interrupted(signum)

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    code = 0
    run_data: Optional[Dict[str, Any]] = None
    try:
        try:
            if own_master:
                port = master_uri.rsplit(":", 1)[1].strip("/")
                master = group.start("rosmaster", ["rosmaster", "--core", "-p", port])
            try:
                wait_for_master(master_uri, master, timeout=20.0 if own_master else 3.0)
            except RuntimeError as err:
                raise BringupError(str(err)) from None
            print(f"bringup: ROS master {master_uri}{'' if own_master else ' (existing)'}")
            import rosgraph

            rosgraph.Master("/bringup").setParam("/use_sim_time", True)
            _start_nodes(group, opts)
            run_data = _drive(opts, group)
        finally:
            stopping = True
            codes = group.stop_all()
        if opts.bag:
            _check_bag(opts.output, codes.get("rosbag_record"))
        if run_data is not None:
            summary = _write_outputs(opts, run_data, master_uri)
            print(format_summary(summary))
            if run_data.get("error"):
                print(f"bringup: run stopped early: {run_data['error']}", file=sys.stderr)
                code = 1
    except BringupError as err:
        print(f"bringup: setup failed: {err}", file=sys.stderr)
        code = 2
    except _Interrupted as err:
        print(f"bringup: interrupted ({err}); everything stopped", file=sys.stderr)
        code = 130 if err.signum == signal.SIGINT else 143
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(f"bringup: output folder {opts.output}")
    return code


def _check_bag(output: Path, code: Optional[int]) -> None:
    if (output / "run.bag.active").exists():
        print(
            f"bringup: warning: rosbag record did not close the bag (exit {code}); "
            f"run `rosbag reindex {output / 'run.bag.active'}`",
            file=sys.stderr,
        )


def main(argv: Optional[List[str]] = None, monitor: Any = None) -> int:
    """The command line; `monitor` (see _Options.monitor) is for programs that run bringup
    in-process and measure the graph while it drives (tools/soak.py)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        opts = _parse_options(argv)
    except SystemExit as exc:  # argparse: --help or a usage error (message already printed)
        return int(exc.code or 0) if isinstance(exc.code, int) else 2
    opts.monitor = monitor
    return run(opts)
