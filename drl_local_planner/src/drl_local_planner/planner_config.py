"""planner_node's parameters and the planner they build: pure, so that evaluation, the
trainer's validation and bag replay run exactly what the node runs, without rospy.

:class:`PlannerNodeConfig` holds the private parameters (read once at start; an unknown key or
a bad value is a ConfigError naming it); :func:`build_planner` makes the safety-wrapped
:class:`~drl_local_planner.local_planner.LocalPlanner` and :func:`goal_monitor` the
move_base goal bookkeeping of those parameters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List, Optional, Sequence

from box2d_sim.config import ConfigError
from drl_local_planner.checkpoint import CheckpointError
from drl_local_planner.local_planner import PLANNERS, SafeLocalPlanner, make_local_planner
from drl_local_planner.planner import GoalMonitor
from drl_local_planner.recovery import BEHAVIORS, RecoveryConfig, RecoveryError
from drl_local_planner.safety import SafetyConfig

__all__ = [
    "PlannerNodeConfig",
    "build_planner",
    "goal_monitor",
    "recovery_config",
    "safety_config",
]


@dataclass
class PlannerNodeConfig:
    """Private parameters of planner_node (read once at start; unknown keys are errors)."""

    planner: str = "d3qn"
    """The local planner: `d3qn` (the learned policy), `dwa`, `vfh` or `ppo`."""
    model: str = ""
    """Checkpoint of a learned planner (d3qn: .pt, or .npz for the numpy backend; ppo: .pt);
    empty = the shipped one. DWA and VFH take none."""
    backend: str = "torch"
    """`torch` or `numpy` (for robots where torch does not install)."""
    num_threads: int = 1
    controller_frequency: float = 5.0
    """Commands per second; the training control rate (0.2 s) by default."""
    cycle_on_costmap: bool = True
    """Run each control cycle as soon as a new costmap arrives (at most controller_frequency,
    and at least once per period), so a command uses the newest map; false = a fixed timer
    like move_base."""
    global_frame: str = "map"
    robot_base_frame: str = "base_link"
    costmap_topic: str = "move_base/local_costmap/costmap"
    scan_topic: str = "scan"
    """LaserScan for the planners that read one (vfh, ppo); unused by d3qn and dwa."""
    scan_timeout: float = 0.5
    use_external_plan: bool = False
    plan_topic: str = "plan"
    """nav_msgs/Path from an external global planner (used when use_external_plan)."""
    planner_frequency: float = 0.5
    """Replans per second on the static map (0 = plan once per goal)."""
    xy_goal_tolerance: float = 0.2
    yaw_goal_tolerance: float = math.pi
    """rad; below pi the robot turns in place to the goal's heading once within
    xy_goal_tolerance (move_base's DWA uses 0.05); pi = the heading does not count."""
    controller_patience: float = 15.0
    """Seconds without getting 0.1 m closer to the goal before the goal is aborted."""
    goal_timeout: float = 300.0
    """Seconds after which a goal is aborted whatever the progress."""
    costmap_timeout: float = 0.5
    odom_timeout: float = 0.5
    transform_tolerance: float = 0.3
    clock_timeout: float = 0.5
    """Wall seconds without the ROS clock advancing (sim time) after which the clock counts
    as stopped: zero twist, as for stale data (the stamps' own clock cannot tell)."""
    robot_radius: float = 0.2
    max_v: float = 0.6
    max_w: float = 0.9
    max_acc_v: float = 3.0
    max_acc_w: float = 9.0
    stop_zone: bool = True
    allow_unknown: bool = True
    """Global planning through unknown map cells."""
    recovery_behaviors: List[str] = field(default_factory=lambda: list(BEHAVIORS))
    """move_base's recovery sequence, run in order when patience runs out or the robot
    oscillates: clear_costmap, rotate, back_off (empty = abort at once)."""
    clear_costmap_service: str = "costmap/clear_costmaps"
    """std_srvs/Empty service the clear_costmap behaviour calls (costmap_node's)."""
    oscillation_timeout: float = 0.0
    """Seconds without moving oscillation_distance that trigger recovery (0 = off)."""
    oscillation_distance: float = 0.5

    def __post_init__(self) -> None:
        if self.planner not in PLANNERS:
            known = ", ".join(PLANNERS)
            raise ConfigError(f"~planner must be one of {known}, got {self.planner!r}")
        if self.model and self.planner in ("dwa", "vfh"):
            raise ConfigError(f"~model is for learned planners; ~planner {self.planner} has none")
        if self.backend not in ("torch", "numpy"):
            raise ConfigError(f"~backend must be 'torch' or 'numpy', got {self.backend!r}")
        for name in (
            "controller_frequency",
            "xy_goal_tolerance",
            "yaw_goal_tolerance",
            "controller_patience",
            "goal_timeout",
            "costmap_timeout",
            "odom_timeout",
            "scan_timeout",
            "transform_tolerance",
            "clock_timeout",
            "robot_radius",
            "max_v",
            "max_w",
            "max_acc_v",
            "max_acc_w",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"~{name} must be a finite number > 0, got {value!r}")
        if not (math.isfinite(self.planner_frequency) and self.planner_frequency >= 0):
            raise ConfigError(f"~planner_frequency must be >= 0, got {self.planner_frequency!r}")
        if self.num_threads < 1:
            raise ConfigError(f"~num_threads must be >= 1, got {self.num_threads}")
        try:
            recovery_config(self)
        except RecoveryError as err:
            text = str(err)
            prefix = "~recovery_" if text.startswith("behaviors") else "~"
            raise ConfigError(prefix + text) from None


def safety_config(cfg: PlannerNodeConfig) -> SafetyConfig:
    """The safety layer's settings of the node's parameters."""
    timeouts = {"costmap": cfg.costmap_timeout, "odom": cfg.odom_timeout}
    if cfg.planner in ("vfh", "ppo"):
        timeouts["scan"] = cfg.scan_timeout
    return SafetyConfig(
        timeouts=timeouts,
        control_period=1.0 / cfg.controller_frequency,
        max_v=cfg.max_v,
        max_w=cfg.max_w,
        max_acc_v=cfg.max_acc_v,
        max_acc_w=cfg.max_acc_w,
        footprint_radius=cfg.robot_radius,
        stop_zone=cfg.stop_zone,
    )


def recovery_config(cfg: PlannerNodeConfig) -> RecoveryConfig:
    """The recovery behaviours of the node's parameters (RecoveryError when wrong)."""
    return RecoveryConfig(
        behaviors=list(cfg.recovery_behaviors),
        oscillation_timeout=cfg.oscillation_timeout,
        oscillation_distance=cfg.oscillation_distance,
    )


def build_planner(cfg: PlannerNodeConfig) -> SafeLocalPlanner:
    """The node's safety-wrapped planner for its parameters (what evaluation runs too)."""
    period = 1.0 / cfg.controller_frequency
    safety = safety_config(cfg)
    options = {}
    if cfg.planner == "dwa":
        options = {
            "max_v": cfg.max_v,
            "max_w": cfg.max_w,
            "robot_radius": cfg.robot_radius,
            "control_period": period,
        }
    elif cfg.planner == "vfh":
        options = {"max_v": cfg.max_v, "max_w": cfg.max_w, "robot_radius": cfg.robot_radius}
    try:
        return make_local_planner(
            cfg.planner,
            model=cfg.model or None,
            safety=safety,
            backend=cfg.backend,
            num_threads=cfg.num_threads,
            **options,
        )
    except ValueError as err:
        if isinstance(err, CheckpointError):
            raise
        raise ConfigError(f"~planner {cfg.planner}: {err}") from None


def goal_monitor(
    cfg: PlannerNodeConfig,
    goal_xy: Sequence[float],
    now: float,
    goal_yaw: Optional[float] = None,
) -> GoalMonitor:
    """The node's goal bookkeeping for one goal: tolerances, patience, time limit."""
    return GoalMonitor(
        goal_xy,
        now,
        cfg.xy_goal_tolerance,
        cfg.controller_patience,
        cfg.goal_timeout,
        goal_yaw=goal_yaw,
        yaw_tolerance=cfg.yaw_goal_tolerance,
    )
