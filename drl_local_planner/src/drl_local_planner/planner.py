"""The local planner's decision core: inputs in hand -> one safe (v, w). No rospy, no clocks.

`LocalPlannerCore.decide` is what the planner node calls every control cycle, what offline
bag replay calls, and what training evaluates: observation builder -> Q-network ->
action table -> safety layer. `GoalMonitor` is the move_base-style bookkeeping around a
goal (reached, no progress for too long, over time).

Frames: the grid, the robot pose and the path passed to `decide` are all in the costmap's
frame (usually `odom`); the node transforms the global plan into it every cycle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List, Mapping, Optional, Sequence, Tuple

import numpy as np

# SE(2) math lives in box2d_sim.pose2d (it wraps the angle); re-exported for older imports.
from box2d_sim.pose2d import compose, invert
from box2d_sim.pose2d import transform_points as transform_path
from drl_local_planner.actions import ActionTable
from drl_local_planner.observation import Observation, ObservationBuilder, ObservationError
from drl_local_planner.safety import CostmapView, SafetyConfig, SafetyLayer

__all__ = [
    "Decision",
    "GoalMonitor",
    "GoalStatus",
    "LocalPlannerCore",
    "compose",
    "invert",
    "straight_path",
    "transform_path",
]


@dataclass
class Decision:
    """What one control cycle decided, and why."""

    command: Tuple[float, float]
    """The (v, w) to publish: the policy's action after the safety layer."""
    action: Optional[int] = None
    """Index into the action table, None when no action could be computed."""
    policy_command: Optional[Tuple[float, float]] = None
    """(v, w) the policy asked for, before the safety layer."""
    q_values: Optional[np.ndarray] = None
    observation: Optional[Observation] = None
    local_goal: Optional[Tuple[float, float]] = None
    """Local goal in the robot frame (x forward, y left)."""
    reasons: List[str] = field(default_factory=list)
    """Why the command was zeroed (empty when the policy's command went out)."""

    @property
    def stopped_by_safety(self) -> bool:
        return bool(self.reasons)


class LocalPlannerCore:
    """Observation -> greedy action -> safety, with the observation history kept per goal."""

    def __init__(
        self, policy, action_table: ActionTable, builder: ObservationBuilder, safety: SafetyLayer
    ) -> None:
        self.policy = policy
        self.actions = action_table
        self.builder = builder
        self.safety = safety

    @classmethod
    def from_parts(
        cls, policy, obs_cfg, action_table: ActionTable, safety_cfg: Optional[SafetyConfig] = None
    ) -> LocalPlannerCore:
        return cls(policy, action_table, ObservationBuilder(obs_cfg), SafetyLayer(safety_cfg))

    def reset(self) -> None:
        """A new goal: forget the map history and the last command (for the limiter)."""
        self.builder.reset()
        self.safety.reset()

    def stop(self, reasons: Sequence[str]) -> Decision:
        """Zero command for a cycle skipped before the policy ran (stale or bad input)."""
        self.safety.reset()
        return Decision(command=(0.0, 0.0), reasons=list(reasons))

    def decide(
        self,
        grid: np.ndarray,
        resolution: float,
        origin_xy: Sequence[float],
        robot_pose: Sequence[float],
        path: np.ndarray,
        velocity: Sequence[float],
        now: float,
        stamps: Mapping[str, Optional[float]],
    ) -> Decision:
        try:
            observation = self.builder.build(
                grid, resolution, origin_xy, robot_pose, path, velocity
            )
        except ObservationError as err:
            return self.stop([f"observation: {err}"])
        q_values = np.asarray(self.policy.q_values(observation), dtype=np.float64)
        if not np.all(np.isfinite(q_values)):
            # NaN Q values would make argmax pick action 0 silently: stop instead.
            decision = self.stop(["non-finite Q values from the policy"])
            decision.q_values, decision.observation = q_values, observation
            return decision
        action = int(np.argmax(q_values))
        v, w = self.actions.command(action)
        view = CostmapView(
            np.asarray(grid),
            float(resolution),
            (float(origin_xy[0]), float(origin_xy[1])),
            tuple(float(p) for p in robot_pose),
        )
        command, reasons = self.safety.filter(
            (v, w),
            now,
            stamps,
            view,
            {"observation maps": observation.maps, "observation vector": observation.vector},
        )
        return Decision(
            command=command,
            action=action,
            policy_command=(float(v), float(w)),
            q_values=q_values,
            observation=observation,
            local_goal=observation.goal,
            reasons=reasons,
        )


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
    ) -> None:
        self.goal = (float(goal_xy[0]), float(goal_xy[1]))
        self.xy_tolerance = xy_tolerance
        self.patience = patience
        self.time_limit = time_limit
        self.progress_distance = progress_distance
        self.start_time = start_time
        self.best_distance = math.inf
        self.last_progress = start_time
        self.reason = ""

    def distance(self, robot_xy: Sequence[float]) -> float:
        return math.hypot(self.goal[0] - robot_xy[0], self.goal[1] - robot_xy[1])

    def update(self, now: float, robot_xy: Sequence[float]) -> str:
        distance = self.distance(robot_xy)
        if distance <= self.xy_tolerance:
            self.reason = f"goal reached: {distance:.3f} m from the goal"
            return GoalStatus.SUCCEEDED
        if distance < self.best_distance - self.progress_distance or self.best_distance == math.inf:
            self.best_distance = distance
            self.last_progress = now
        if now - self.last_progress > self.patience:
            self.reason = (
                f"no progress for {now - self.last_progress:.1f} s "
                f"(patience {self.patience:g} s), {distance:.2f} m from the goal"
            )
            return GoalStatus.ABORTED
        if now - self.start_time > self.time_limit:
            self.reason = (
                f"goal not reached within {self.time_limit:g} s, {distance:.2f} m from the goal"
            )
            return GoalStatus.ABORTED
        return GoalStatus.ACTIVE


def straight_path(
    start_xy: Sequence[float], goal_xy: Sequence[float], spacing: float = 0.1
) -> np.ndarray:
    """A straight line start -> goal (N, 2): the plan when there is no map to plan on."""
    start = np.asarray(start_xy[:2], dtype=np.float64)
    goal = np.asarray(goal_xy[:2], dtype=np.float64)
    count = max(2, math.ceil(float(np.linalg.norm(goal - start)) / spacing) + 1)
    return np.linspace(start, goal, count)
