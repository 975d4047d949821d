"""Dynamic Window Approach (Fox, Burgard & Thrun 1997) on the local costmap, as move_base's
DWA local planner does it: sample (v, w) in the window the accelerations allow, roll each
arc out, score goal progress, clearance and speed, never pick an arc through a lethal cell.

Sees only what the robot sees: the costmap, the pose and velocity, and the local goal on the
global plan. Commands are continuous (v, w) within 0..max_v, |w| <= max_w.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Optional, Sequence, Tuple

import numpy as np

from box2d_sim.config import load_dataclass
from drl_local_planner.local_planner import Decision, LocalPlanner, PlannerInputs
from drl_local_planner.observation import ObservationError, local_goal

__all__ = ["DWAConfig", "DWAPlanner"]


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
    """Local goal: metres along the global plan."""

    @classmethod
    def from_dict(cls, data: Optional[Mapping[str, Any]]) -> DWAConfig:
        return load_dataclass(cls, dict(data or {}), where="dwa")


class DWAPlanner(LocalPlanner):
    """Sample the dynamic window, roll out arcs on the costmap, pick the best-scoring one."""

    name = "dwa"

    def __init__(self, cfg: Optional[DWAConfig] = None) -> None:
        self.cfg = cfg or DWAConfig()

    def decide(self, inputs: PlannerInputs) -> Decision:
        try:
            goal = local_goal(inputs.plan, inputs.robot_pose, self.cfg.lookahead)
        except ObservationError as err:
            return Decision(command=(0.0, 0.0), reasons=[f"local goal: {err}"])
        grid = np.asarray(inputs.grid)
        command = self.command(
            grid, inputs.resolution, inputs.origin, inputs.robot_pose, inputs.velocity, goal
        )
        return Decision(command=command, local_goal=goal)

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
