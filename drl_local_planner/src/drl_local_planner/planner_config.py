"""planner_node's parameters and the planner they build: pure, so that evaluation, the
trainer's validation and bag replay run exactly what the node runs, without rospy.

:class:`PlannerNodeConfig` holds the private parameters (read once at start; an unknown key or
a bad value is a ConfigError naming it); :func:`build_planner` makes the safety-wrapped
:class:`~drl_local_planner.local_planner.LocalPlanner` and :func:`goal_monitor` the
move_base goal bookkeeping of those parameters. :data:`RECONFIGURABLE` names the ones
dynamic_reconfigure may change while the node runs; :func:`reconfigure` checks a change as
at start, :func:`retune_planner` and :func:`retune_goal` give it to a running planner and
goal.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from box2d_sim.config import ConfigError, load_dataclass
from drl_local_planner.checkpoint import CheckpointError
from drl_local_planner.costmap2d_params import from_costmap2d, read_costmap_files, robot_radius_of
from drl_local_planner.local_planner import PLANNERS, SafeLocalPlanner, make_local_planner
from drl_local_planner.planner import GoalMonitor, ReplanSchedule
from drl_local_planner.recovery import BEHAVIORS, GoalRecovery, RecoveryConfig, RecoveryError
from drl_local_planner.safety import SafetyConfig

__all__ = [
    "RECONFIGURABLE",
    "PlannerNodeConfig",
    "build_planner",
    "goal_monitor",
    "load_config",
    "reconfigure",
    "recovery_config",
    "retune_goal",
    "retune_planner",
    "safety_config",
]

RECONFIGURABLE: Tuple[str, ...] = (
    "max_v",
    "max_w",
    "max_acc_v",
    "max_acc_w",
    "stop_zone",
    "stop_zone_decel",
    "xy_goal_tolerance",
    "yaw_goal_tolerance",
    "controller_patience",
    "goal_timeout",
    "planner_frequency",
    "allow_unknown",
    "oscillation_timeout",
    "oscillation_distance",
)
"""What dynamic_reconfigure may change while the node runs (``cfg/Planner.cfg``): limits,
stop zone, tolerances, patience, replanning, oscillation detection; each takes effect from
the next control cycle, on the current goal too. The rest is read once at start: the planner
and its model, frames and topics, ``controller_frequency`` (the learned policy's control
period), ``robot_radius`` (the costmap's inflation is built for it), the staleness limits
(safety margins, not tuning) and the recovery sequence."""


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
    bf16: bool = False
    """d3qn: run the network in bfloat16 (channels_last). Off: on the shipped model it picks
    another action in 26 % of cycles (its Q values are near-tied across turn rates)."""
    turn_hysteresis: float = 3.0
    """d3qn: Q margin within which the last turn rate is kept over the argmax (0 = plain
    argmax). 3 cut mean |dw| about threefold at the same success (README, Results)."""
    safe_action_fallback: bool = False
    """d3qn: when the stop zone blocks the network's action, send the highest-valued action
    the stop zone allows instead of a zero twist (stale or bad input still stops)."""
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
    stop_zone_decel: float = 0.0
    """m/s^2 the base brakes at: the stop zone sweeps the footprint for one period plus the
    braking from that command, so the robot can still stop after it (0: one period)."""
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
        if not (math.isfinite(self.stop_zone_decel) and self.stop_zone_decel >= 0):
            raise ConfigError(f"~stop_zone_decel must be >= 0, got {self.stop_zone_decel!r}")
        if not (math.isfinite(self.planner_frequency) and self.planner_frequency >= 0):
            raise ConfigError(f"~planner_frequency must be >= 0, got {self.planner_frequency!r}")
        if self.num_threads < 1:
            raise ConfigError(f"~num_threads must be >= 1, got {self.num_threads}")
        if not (math.isfinite(self.turn_hysteresis) and self.turn_hysteresis >= 0):
            raise ConfigError(f"~turn_hysteresis must be >= 0, got {self.turn_hysteresis!r}")
        try:
            recovery_config(self)
        except RecoveryError as err:
            text = str(err)
            prefix = "~recovery_" if text.startswith("behaviors") else "~"
            raise ConfigError(prefix + text) from None


def load_config(params: Mapping[str, Any]) -> Tuple[PlannerNodeConfig, List[str]]:
    """The node's config from its private parameters; (config, notes to log).

    ``~costmap_yaml`` (a costmap_2d YAML file or a list, as costmap_node takes it) gives the
    robot's size unless ``~robot_radius`` is set: its ``robot_radius``, or for a
    ``footprint`` the circumscribed radius (this node plans and checks the stop zone for a
    disc; a footprint is covered by the disc around it). Every other key of the file is the
    costmap's business, not read here."""
    params = dict(params)
    files = params.pop("costmap_yaml", [])
    notes: List[str] = []
    if isinstance(files, str):
        files = [files] if files.strip() else []
    if not isinstance(files, (list, tuple)):
        raise ConfigError(f"~costmap_yaml: expected a file name or a list of them, got {files!r}")
    if files:
        layered, _ = read_costmap_files(files)
        mapped, _ = from_costmap2d(layered, where=" + ".join(files) + ": ")
        radius = robot_radius_of(mapped)
        if radius is not None and "robot_radius" not in params:
            params["robot_radius"] = radius
            shape = "footprint's circumscribed radius" if mapped.get("footprint") else "radius"
            notes.append(f"~robot_radius {radius:g} m: the {shape} in {', '.join(files)}")
    return load_dataclass(PlannerNodeConfig, params, where="~"), notes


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
        stop_zone_decel=cfg.stop_zone_decel,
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
    elif cfg.planner == "d3qn":
        options = {"turn_hysteresis": cfg.turn_hysteresis, "bf16": cfg.bf16}
    try:
        return make_local_planner(
            cfg.planner,
            model=cfg.model or None,
            safety=safety,
            backend=cfg.backend,
            num_threads=cfg.num_threads,
            safe_action_fallback=cfg.safe_action_fallback,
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


def reconfigure(
    cfg: PlannerNodeConfig, changes: Mapping[str, Any]
) -> Tuple[PlannerNodeConfig, Dict[str, str]]:
    """`cfg` with `changes` (name -> value, as dynamic_reconfigure sends them) applied one by
    one, each checked as at start: (the new config, name -> why each refused change was
    refused). A refused change keeps its old value; the others still apply. A name outside
    :data:`RECONFIGURABLE` is refused as read once at start. `cfg` itself is not changed."""
    refused: Dict[str, str] = {}
    current = cfg
    for name, value in changes.items():
        if name not in RECONFIGURABLE:
            known = {f.name for f in dataclasses.fields(PlannerNodeConfig)}
            why = "read once at start" if name in known else "unknown parameter"
            refused[name] = f"~{name}: {why}, not reconfigurable"
            continue
        if value == getattr(current, name):
            continue
        values = dataclasses.asdict(current)
        values[name] = value
        try:
            current = load_dataclass(PlannerNodeConfig, values, where="~")
        except ConfigError as err:
            refused[name] = str(err)
    return current, refused


def retune_planner(planner: SafeLocalPlanner, cfg: PlannerNodeConfig) -> None:
    """Give a running planner the limits and stop-zone switch of `cfg` (reconfigured): the
    safety layer keeps its last command as the acceleration limits' reference, and DWA and
    VFH plan with the new speed limits. The learned planners' action tables are their own;
    the safety layer caps what they choose."""
    planner.safety.retune(safety_config(cfg))
    inner = planner.planner
    if cfg.planner in ("dwa", "vfh"):
        inner.cfg = dataclasses.replace(inner.cfg, max_v=cfg.max_v, max_w=cfg.max_w)


def retune_goal(
    cfg: PlannerNodeConfig,
    monitor: Optional[GoalMonitor] = None,
    replan: Optional[ReplanSchedule] = None,
    recovery: Optional[GoalRecovery] = None,
) -> None:
    """Give the running goal's bookkeeping the tolerances, patience, time limit, replanning
    rate and oscillation settings of `cfg` (reconfigured). Time already elapsed stays
    counted: a shorter `goal_timeout` than the goal has run ends it at the next cycle."""
    if monitor is not None:
        monitor.xy_tolerance = cfg.xy_goal_tolerance
        monitor.yaw_tolerance = cfg.yaw_goal_tolerance
        monitor.patience = cfg.controller_patience
        monitor.time_limit = cfg.goal_timeout
    if replan is not None:
        replan.set_frequency(cfg.planner_frequency)
    if recovery is not None:
        recovery.retune(recovery_config(cfg))
