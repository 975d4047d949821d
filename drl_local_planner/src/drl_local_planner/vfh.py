"""Vector Field Histogram (Borenstein & Koren 1991) on the raw laser scan: the classical
method of the paper's laser-noise experiment (Fig. 6).

Pick the free direction closest to the local goal; slow down when turning or near obstacles.
Reads the scan (``PlannerInputs.scan``), the pose and the global plan; no costmap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Optional, Sequence, Tuple

import numpy as np

from box2d_sim.config import load_dataclass
from drl_local_planner.local_planner import Decision, LocalPlanner, PlannerInputs
from drl_local_planner.observation import ObservationError, local_goal

__all__ = ["VFHConfig", "VFHPlanner"]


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

    @classmethod
    def from_dict(cls, data: Optional[Mapping[str, Any]]) -> VFHConfig:
        return load_dataclass(cls, dict(data or {}), where="vfh")


class VFHPlanner(LocalPlanner):
    """Steer to the free sector nearest the goal direction."""

    name = "vfh"
    needs_scan = True

    def __init__(self, cfg: Optional[VFHConfig] = None) -> None:
        self.cfg = cfg or VFHConfig()

    def decide(self, inputs: PlannerInputs) -> Decision:
        scan = inputs.scan
        if scan is None:
            return Decision(command=(0.0, 0.0), reasons=["vfh: no laser scan"])
        try:
            goal = local_goal(inputs.plan, inputs.robot_pose, self.cfg.lookahead)
        except ObservationError as err:
            return Decision(command=(0.0, 0.0), reasons=[f"local goal: {err}"])
        laser_yaw = float(scan.laser_pose[2]) - float(inputs.robot_pose[2])
        return Decision(command=self.command(scan, goal, laser_yaw), local_goal=goal)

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
