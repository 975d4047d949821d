"""move_base's bookkeeping around a goal, shared by planner_node and evaluation. No rospy.

- :class:`GoalMonitor`: goal reached, no progress for too long (``controller_patience``),
  over time (``goal_timeout``).
- :class:`ReplanSchedule`: when the global plan is due again (``planner_frequency``).
- plan helpers: a straight line when there is no map, a plan moved into another frame.

The decision of each cycle is a :class:`drl_local_planner.local_planner.LocalPlanner`'s
(``Decision`` is re-exported here for older imports).
"""

from __future__ import annotations

import math
from typing import Optional, Sequence, Tuple

import numpy as np

# SE(2) math lives in box2d_sim.pose2d (it wraps the angle); re-exported for older imports.
from box2d_sim.pose2d import compose, invert
from box2d_sim.pose2d import transform_points as transform_path
from drl_local_planner.local_planner import Decision

__all__ = [
    "Decision",
    "GoalMonitor",
    "GoalStatus",
    "ReplanSchedule",
    "compose",
    "disc_blocked",
    "invert",
    "nearest_free_point",
    "straight_path",
    "transform_path",
    "turn_to_yaw",
]


_SLACK = 1e-6
"""Seconds: how much a measured duration may exceed a limit before it counts as over."""


class GoalStatus:
    ACTIVE = "active"
    SUCCEEDED = "succeeded"
    ABORTED = "aborted"


class GoalMonitor:
    """move_base's goal bookkeeping: tolerance, patience (no progress) and a time limit.

    Progress means getting at least `progress_distance` closer to the goal than ever before;
    `patience` seconds without it abort the goal, as `controller_patience` does in move_base.
    """

    def __init__(
        self,
        goal_xy: Sequence[float],
        start_time: float,
        xy_tolerance: float,
        patience: float,
        time_limit: float,
        progress_distance: float = 0.1,
        goal_yaw: Optional[float] = None,
        yaw_tolerance: float = math.pi,
    ) -> None:
        self.goal = (float(goal_xy[0]), float(goal_xy[1]))
        self.goal_yaw = None if goal_yaw is None else float(goal_yaw)
        self.yaw_tolerance = float(yaw_tolerance)
        self.xy_reached = False
        """Latched once within xy_tolerance (the robot then turns to the goal's yaw)."""
        self.yaw_error = 0.0
        self.xy_tolerance = xy_tolerance
        self.patience = patience
        self.time_limit = time_limit
        self.progress_distance = progress_distance
        self.start_time = start_time
        self.best_distance = math.inf
        self.last_progress = start_time
        self.reason = ""
        self.stalled = False
        """True when the last abort was for lack of progress (patience), not the time limit."""

    def distance(self, robot_xy: Sequence[float]) -> float:
        return math.hypot(self.goal[0] - robot_xy[0], self.goal[1] - robot_xy[1])

    def update(
        self, now: float, robot_xy: Sequence[float], robot_yaw: Optional[float] = None
    ) -> str:
        """The goal's status at ``now``. With a goal yaw and ``yaw_tolerance`` < pi, reaching
        the position latches :attr:`xy_reached` and success waits for the heading (move_base's
        ``yaw_goal_tolerance``, DWA's latched xy tolerance); :attr:`yaw_error` is what is left
        to turn."""
        distance = self.distance(robot_xy)
        if distance <= self.xy_tolerance:
            self.xy_reached = True
        if self.xy_reached:
            if self.goal_yaw is None or robot_yaw is None or self.yaw_tolerance >= math.pi:
                self.reason = f"goal reached: {distance:.3f} m from the goal"
                return GoalStatus.SUCCEEDED
            error = math.atan2(
                math.sin(self.goal_yaw - robot_yaw), math.cos(self.goal_yaw - robot_yaw)
            )
            self.yaw_error = error
            if abs(error) <= self.yaw_tolerance:
                self.reason = (
                    f"goal reached: {distance:.3f} m from the goal, "
                    f"heading {abs(error):.3f} rad off"
                )
                return GoalStatus.SUCCEEDED
        if distance < self.best_distance - self.progress_distance or self.best_distance == math.inf:
            self.best_distance = distance
            self.last_progress = now
        # Durations compared with a microsecond of slack: a difference of two float stamps
        # lands on either side of a whole number of periods, by the stamps' magnitude.
        if now - self.last_progress > self.patience + _SLACK:
            self.reason = (
                f"no progress for {now - self.last_progress:.1f} s "
                f"(patience {self.patience:g} s), {distance:.2f} m from the goal"
            )
            self.stalled = True
            return GoalStatus.ABORTED
        if now - self.start_time > self.time_limit + _SLACK:
            self.reason = (
                f"goal not reached within {self.time_limit:g} s, {distance:.2f} m from the goal"
            )
            return GoalStatus.ABORTED
        return GoalStatus.ACTIVE

    def check_time(self, now: float) -> str:
        """The limits alone, for a cycle without a robot pose (costmap, odom or tf missing):
        no pose is no progress, so patience and the time limit run on as in :meth:`update`."""
        if now - self.last_progress > self.patience + _SLACK:
            self.reason = (
                f"no progress for {now - self.last_progress:.1f} s "
                f"(patience {self.patience:g} s) while inputs were missing"
            )
            return GoalStatus.ABORTED
        if now - self.start_time > self.time_limit + _SLACK:
            self.reason = f"goal not reached within {self.time_limit:g} s (inputs missing)"
            return GoalStatus.ABORTED
        return GoalStatus.ACTIVE

    def restart_patience(self, now: float) -> None:
        """Patience counts afresh from ``now`` (after a recovery behaviour, as move_base)."""
        self.last_progress = float(now)
        self.best_distance = math.inf
        self.stalled = False

    def shift_time(self, offset: float) -> None:
        """Move every stored time by ``offset`` (the clock jumped: what elapsed stays counted)."""
        self.start_time += offset
        self.last_progress += offset


class ReplanSchedule:
    """Replans at ``frequency`` per second of the given clock (0: once per goal, never again).

    The node and the evaluation both ask :meth:`due` once per control cycle, so a figure from
    evaluation replans exactly when the robot would.
    """

    def __init__(self, frequency: float, start_time: float) -> None:
        self.period = math.inf
        self.set_frequency(frequency)
        self.last = float(start_time)

    def set_frequency(self, frequency: float) -> None:
        """Replan at ``frequency`` from now on (dynamic reconfigure); the next replan is one
        new period after the last one."""
        if not (math.isfinite(frequency) and frequency >= 0.0):
            raise ValueError(f"planner frequency must be finite and >= 0, got {frequency}")
        self.period = 1.0 / frequency if frequency > 0 else math.inf

    def due(self, now: float) -> bool:
        """True when a replan is due at ``now`` (and counts it as done)."""
        if now - self.last >= self.period:
            self.last = float(now)
            return True
        return False

    def shift_time(self, offset: float) -> None:
        """Move the last replan time by ``offset`` (the clock jumped)."""
        self.last += offset


def straight_path(
    start_xy: Sequence[float], goal_xy: Sequence[float], spacing: float = 0.1
) -> np.ndarray:
    """A straight line start -> goal (N, 2): the plan when there is no map to plan on."""
    start = np.asarray(start_xy[:2], dtype=np.float64)
    goal = np.asarray(goal_xy[:2], dtype=np.float64)
    count = max(2, math.ceil(float(np.linalg.norm(goal - start)) / spacing) + 1)
    return np.linspace(start, goal, count)


def disc_blocked(
    grid: np.ndarray,
    resolution: float,
    origin: Sequence[float],
    center: Sequence[float],
    radius: float,
    threshold: int,
) -> bool:
    """True when a cell of ``grid`` (OccupancyGrid values, ``grid[my, mx]``) whose centre lies
    within ``radius`` of ``center`` holds a value >= ``threshold``; cells outside the grid
    are not obstacles. The goal check of an external plan (move_base: a goal inside an
    obstacle is refused)."""
    arr = np.asarray(grid)
    res = float(resolution)
    cx, cy = float(center[0]) - float(origin[0]), float(center[1]) - float(origin[1])
    reach = math.ceil(radius / res) + 1
    mx0, my0 = math.floor(cx / res), math.floor(cy / res)
    xs = np.arange(max(0, mx0 - reach), min(arr.shape[1], mx0 + reach + 1))
    ys = np.arange(max(0, my0 - reach), min(arr.shape[0], my0 + reach + 1))
    if xs.size == 0 or ys.size == 0:
        return False
    gx, gy = np.meshgrid((xs + 0.5) * res - cx, (ys + 0.5) * res - cy)
    near = np.hypot(gx, gy) <= max(radius, 0.5 * res)
    window = arr[ys[0] : ys[-1] + 1, xs[0] : xs[-1] + 1]
    return bool(np.any(window[near] >= threshold))


def nearest_free_point(
    grid: np.ndarray,
    resolution: float,
    origin: Sequence[float],
    point: Sequence[float],
    robot_radius: float,
    allow_unknown: bool = True,
    max_distance: float = 1.0,
    occupied_threshold: int = 65,
) -> Optional[Tuple[float, float]]:
    """The centre of the free cell (not blocked once obstacles are inflated by the robot
    radius, as the A* planner sees them) nearest to ``point``, within ``max_distance``;
    ``point`` itself when its cell is free; None when none is near or it is off the map.

    A robot touching an obstacle starts inside the inflated region: move_base plans from it
    anyway (its planners clear the robot's own cell); here the plan starts at this point."""
    from drl_local_planner.global_planner import _obstacle_mask, inflate_obstacles

    arr = np.asarray(grid).astype(np.int16)
    res = float(resolution)
    fx = (float(point[0]) - float(origin[0])) / res
    fy = (float(point[1]) - float(origin[1])) / res
    if not (math.isfinite(fx) and math.isfinite(fy)):  # 1e308 m away: off any map
        return None
    mx, my = math.floor(fx), math.floor(fy)
    if not (0 <= mx < arr.shape[1] and 0 <= my < arr.shape[0]):
        return None
    reach = math.ceil((max_distance + robot_radius) / res) + 1
    x0, x1 = max(0, mx - reach), min(arr.shape[1], mx + reach + 1)
    y0, y1 = max(0, my - reach), min(arr.shape[0], my + reach + 1)
    obstacles = _obstacle_mask(arr[y0:y1, x0:x1], allow_unknown, occupied_threshold)
    blocked, _ = inflate_obstacles(obstacles, res, robot_radius)
    if not blocked[my - y0, mx - x0]:
        return (float(point[0]), float(point[1]))
    free_y, free_x = np.nonzero(~blocked)
    if free_x.size == 0:
        return None
    cx = float(origin[0]) + (free_x + x0 + 0.5) * res
    cy = float(origin[1]) + (free_y + y0 + 0.5) * res
    d = np.hypot(cx - float(point[0]), cy - float(point[1]))
    best = int(np.argmin(d))
    if d[best] > max_distance:
        return None
    return (float(cx[best]), float(cy[best]))


def turn_to_yaw(error: float, max_w: float, gain: float = 2.0, min_w: float = 0.2) -> float:
    """The in-place turn rate [rad/s] towards a heading ``error`` [rad] away: proportional,
    at least ``min_w`` (a base's static friction), at most ``max_w``."""
    w = gain * float(error)
    w = math.copysign(max(abs(w), min(min_w, max_w)), w) if w else 0.0
    return max(-max_w, min(max_w, w))
