"""Classical baselines on the same envs and metrics as the learned policy.

- `VFHPlanner`: Vector Field Histogram (Borenstein & Koren 1991) on the raw lidar scan, the
  classical method of the paper's noise experiment (Fig. 6).
- `DWAPlanner`: a dynamic-window sampling planner (Fox et al. 1997) scored on the local
  costmap, like move_base's DWA, which is what our users run today.

Both return continuous (v, w) within the policy's limits (0..0.6 m/s, |w| <= 0.9 rad/s) and
see only what the robot sees: the scan or the costmap, the pose, and the local goal on the
global path. No learning, no ground truth. They drive either transport: `InProcessNavEnv`
and `training.ros_env.RosBridgeNavEnv` both offer `last_scan()`, `costmap_view()` and `path`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import numpy as np

from drl_local_planner.observation import local_goal

__all__ = ["DWAConfig", "DWAPlanner", "VFHConfig", "VFHPlanner", "robot_state"]


def robot_state(env) -> Tuple[Tuple[float, float, float], Tuple[float, float]]:
    """(pose, (v, w)) of the env's robot at the current step.

    The ROS env reports them from the sim's step answer and odometry, the in-process env
    from its simulator; both as `robot_pose()` and `robot_velocity()`.
    """
    return tuple(env.robot_pose()), tuple(env.robot_velocity())


@dataclass
class VFHConfig:
    sectors: int = 72
    """Angular sectors over the full circle (5 degrees each)."""
    window: float = 2.0
    """Obstacles farther than this [m] do not count."""
    robot_radius: float = 0.2
    safety_margin: float = 0.15
    threshold: float = 0.8
    """Sector density above which a direction is blocked."""
    max_v: float = 0.6
    max_w: float = 0.9
    heading_gain: float = 1.5
    lookahead: float = 2.0


class VFHPlanner:
    """Pick the free direction closest to the goal; slow down when turning or near obstacles."""

    def __init__(self, cfg: Optional[VFHConfig] = None) -> None:
        self.cfg = cfg or VFHConfig()

    def histogram(self, angles: np.ndarray, ranges: np.ndarray) -> np.ndarray:
        """Obstacle density per sector, each hit enlarged by the robot radius + margin."""
        cfg = self.cfg
        valid = np.isfinite(ranges) & (ranges < cfg.window)
        hist = np.zeros(cfg.sectors)
        if not np.any(valid):
            return hist
        a, r = angles[valid], np.maximum(ranges[valid], 1e-3)
        # Certainty grows as obstacles get closer (the classical a - b*d magnitude).
        magnitude = (cfg.window - r) / cfg.window
        enlarge = np.arcsin(np.clip((cfg.robot_radius + cfg.safety_margin) / r, 0.0, 1.0))
        width = 2 * math.pi / cfg.sectors
        centres = (np.arange(cfg.sectors) + 0.5) * width - math.pi
        diff = np.abs((centres[None, :] - a[:, None] + math.pi) % (2 * math.pi) - math.pi)
        covered = diff <= enlarge[:, None] + width / 2
        hist = (covered * magnitude[:, None]).sum(axis=0)
        return hist

    def command(
        self, scan, goal_in_robot: Sequence[float], laser_yaw: float = 0.0
    ) -> Tuple[float, float]:
        cfg = self.cfg
        ranges = np.asarray(scan.ranges, dtype=np.float64)
        angles = scan.angle_min + scan.angle_increment * np.arange(ranges.size) + laser_yaw
        # REP 117: NaN and -inf are invalid readings, not obstacles.
        ranges = np.where(np.isnan(ranges) | (ranges < scan.range_min), np.inf, ranges)
        hist = self.histogram(angles, ranges)
        width = 2 * math.pi / cfg.sectors
        centres = (np.arange(cfg.sectors) + 0.5) * width - math.pi
        # The laser sees only the front half: behind the robot counts as blocked.
        visible = np.abs(centres) <= (ranges.size * scan.angle_increment) / 2
        free = (hist < cfg.threshold) & visible
        goal_angle = math.atan2(goal_in_robot[1], goal_in_robot[0])
        if not np.any(free):
            return 0.0, math.copysign(cfg.max_w, goal_angle or 1.0)  # turn in place
        cost = np.abs((centres - goal_angle + math.pi) % (2 * math.pi) - math.pi)
        cost[~free] = np.inf
        heading = float(centres[int(np.argmin(cost))])
        w = float(np.clip(cfg.heading_gain * heading, -cfg.max_w, cfg.max_w))
        front = np.abs(angles) < math.radians(30)
        clearance = float(np.min(ranges[front], initial=np.inf)) if np.any(front) else np.inf
        slow = max(0.0, 1.0 - abs(heading) / (math.pi / 2))
        near = min(1.0, max(0.0, (clearance - cfg.robot_radius) / 1.0))
        distance = math.hypot(goal_in_robot[0], goal_in_robot[1])
        v = cfg.max_v * slow * near * min(1.0, distance / 0.5)
        return float(v), w

    def act(self, env) -> Tuple[float, float]:
        """(v, w) for the env's current state (either transport)."""
        scan = env.last_scan()
        pose, _ = robot_state(env)
        goal = local_goal(env.path, pose, self.cfg.lookahead)
        laser_yaw = scan.laser_pose[2] - pose[2]
        return self.command(scan, goal, laser_yaw)


@dataclass
class DWAConfig:
    max_v: float = 0.6
    max_w: float = 0.9
    acc_v: float = 1.0
    acc_w: float = 3.0
    control_period: float = 0.2
    sim_time: float = 1.5
    """Seconds each sampled arc is rolled out."""
    v_samples: int = 7
    w_samples: int = 15
    robot_radius: float = 0.2
    lethal: int = 99
    """Costmap values >= this are collisions for the footprint centre (inscribed = 99)."""
    goal_weight: float = 1.0
    clearance_weight: float = 0.3
    speed_weight: float = 0.3
    lookahead: float = 2.0


class DWAPlanner:
    """Sample the dynamic window, roll out arcs on the costmap, pick the best-scoring one."""

    def __init__(self, cfg: Optional[DWAConfig] = None) -> None:
        self.cfg = cfg or DWAConfig()

    def command(
        self,
        grid: np.ndarray,
        resolution: float,
        origin: Sequence[float],
        pose: Sequence[float],
        velocity: Sequence[float],
        goal_in_robot: Sequence[float],
    ) -> Tuple[float, float]:
        cfg = self.cfg
        v0, w0 = velocity
        dt = cfg.control_period
        vs = np.linspace(
            max(0.0, v0 - cfg.acc_v * dt), min(cfg.max_v, v0 + cfg.acc_v * dt), cfg.v_samples
        )
        ws = np.linspace(
            max(-cfg.max_w, w0 - cfg.acc_w * dt), min(cfg.max_w, w0 + cfg.acc_w * dt), cfg.w_samples
        )
        V, W = np.meshgrid(vs, ws, indexing="ij")
        V, W = V.ravel(), W.ravel()
        steps = max(2, round(cfg.sim_time / 0.1))
        t = np.arange(1, steps + 1) * (cfg.sim_time / steps)
        x0, y0, yaw0 = pose
        # Exact unicycle arcs in the robot frame, vectorised over samples and time.
        theta = W[:, None] * t[None, :]
        straight = np.abs(W) < 1e-6
        safe_w = np.where(straight, 1.0, W)
        xr = np.where(
            straight[:, None], V[:, None] * t[None, :], V[:, None] / safe_w[:, None] * np.sin(theta)
        )
        yr = np.where(straight[:, None], 0.0, V[:, None] / safe_w[:, None] * (1 - np.cos(theta)))
        c, s = math.cos(yaw0), math.sin(yaw0)
        xw, yw = x0 + c * xr - s * yr, y0 + s * xr + c * yr
        mx = np.floor((xw - origin[0]) / resolution).astype(int)
        my = np.floor((yw - origin[1]) / resolution).astype(int)
        h, w = grid.shape
        inside = (mx >= 0) & (mx < w) & (my >= 0) & (my < h)
        costs = np.zeros_like(xw)
        costs[inside] = grid[my[inside], mx[inside]]
        collides = (costs >= cfg.lethal).any(axis=1)
        clearance = 1.0 - costs.max(axis=1) / 100.0
        gx, gy = goal_in_robot
        end_x, end_y = xr[:, -1], yr[:, -1]
        goal_distance = np.hypot(gx - end_x, gy - end_y)
        goal_score = 1.0 - goal_distance / max(1e-6, math.hypot(gx, gy) + cfg.max_v * cfg.sim_time)
        score = (
            cfg.goal_weight * goal_score
            + cfg.clearance_weight * clearance
            + cfg.speed_weight * V / cfg.max_v
        )
        score[collides] = -np.inf
        if not np.isfinite(score).any():
            return 0.0, math.copysign(cfg.max_w, math.atan2(gy, gx) or 1.0)  # recovery turn
        best = int(np.argmax(score))
        return float(V[best]), float(W[best])

    def act(self, env) -> Tuple[float, float]:
        grid, resolution, origin = env.costmap_view()
        pose, velocity = robot_state(env)
        goal = local_goal(env.path, pose, self.cfg.lookahead)
        return self.command(grid, resolution, origin, pose, velocity, goal)
