"""One simulated robot in one world, stepped a control period at a time: the episode core.

`Simulation` is what both transports drive: the ROS node (`box2d_sim.node`) wraps it in
topics and services, and the in-process training env calls it directly, so a step through
ROS and a step in-process are the same computation. No rospy, no wall clock.

Worlds come from a world YAML (`world_file`) or from the seeded scenario generator
(`generate: true`), which also picks the start and goal of every episode.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np

from box2d_sim.config import check
from box2d_sim.errors import ConfigError, ScenarioError
from box2d_sim.loaders import load_model, load_world
from box2d_sim.plugins import DiffDrive, LaserReading, Lidar, PluginSpec
from box2d_sim.scenario import FAMILIES, ScenarioConfig, generate_scenario, sample_start_goal
from box2d_sim.world import CircleFootprint, RobotModel, StepReport, World

__all__ = ["Episode", "Simulation", "SimulationConfig", "default_model_file", "default_world_file"]

_PACKAGE_DIR = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def default_world_file() -> str:
    return os.path.join(_PACKAGE_DIR, "worlds", "default.world.yaml")


def default_model_file() -> str:
    return os.path.join(_PACKAGE_DIR, "models", "robot.model.yaml")


@dataclass
class SimulationConfig:
    """Everything about the simulated world; flat so that `_key:=value` works with rosrun."""

    generate: bool = False
    """True: every reset builds a new world with the scenario generator; False: world_file."""
    world_file: str = ""
    """World YAML (flatland-like); empty = the shipped default world."""
    robot_model: str = ""
    """Robot model YAML for generated worlds; empty = the shipped model."""
    robot_name: str = "robot"
    """The robot of the world that cmd_vel drives and whose sensors are published."""
    start_pose: Optional[List[float]] = None
    """World files: [x, y, yaw] of the robot at start, instead of the file's pose (checked:
    inside the world, footprint clear of obstacles)."""
    control_period: float = 0.2
    """Sim seconds per step (one ~step call, one free-run tick) [s]."""
    physics_hz: float = 50.0
    """Box2D substeps per sim second for generated worlds."""
    seed: int = 0
    """Seed of the first world; later resets without a seed draw from it."""
    arena_size: float = 10.0
    """Generated worlds: side of the square arena [m]."""
    family: str = "clutter"
    """Generated worlds: clutter, posts, office, warehouse or traps (box2d_sim.scenario)."""
    num_static_obstacles: int = 20
    num_moving_obstacles: int = 5
    min_goal_distance: float = 1.0
    """Generated start-goal pairs are this far apart at least [m] ..."""
    max_goal_distance: float = 8.0
    """... and at most [m]."""
    lidar_beams: Optional[int] = None
    """Overrides of the model's lidar settings (None = as in the model file)."""
    lidar_range_max: Optional[float] = None
    lidar_noise_std: Optional[float] = None
    lidar_update_rate: Optional[float] = None
    cmd_timeout: Optional[float] = None
    """Override of the drive's command timeout [s of sim time]."""

    def __post_init__(self) -> None:
        check(
            math.isfinite(self.control_period) and self.control_period > 0,
            "control_period",
            f"must be > 0, got {self.control_period}",
        )
        check(self.physics_hz > 0, "physics_hz", f"must be > 0, got {self.physics_hz}")
        substeps = self.control_period * self.physics_hz
        check(
            abs(substeps - round(substeps)) < 1e-6,
            "control_period",
            f"{self.control_period} s is not a whole number of physics substeps at "
            f"{self.physics_hz} Hz",
        )
        check(self.seed >= 0, "seed", f"must be >= 0, got {self.seed}")
        check(self.family in FAMILIES, "family", f"must be one of {FAMILIES}, got {self.family!r}")


@dataclass
class Episode:
    start: Tuple[float, float, float]
    goal: Tuple[float, float]
    world_id: str
    seed: int


class Simulation:
    """A world, its controlled robot, and the episode bookkeeping (time, steps, start/goal)."""

    def __init__(self, config: SimulationConfig) -> None:
        self.config = config
        self.model = _apply_overrides(
            load_model(config.robot_model or default_model_file()), config
        )
        self._world_spec = None
        if not config.generate:
            self._world_spec = load_world(config.world_file or default_world_file())
            names = [entry.name for entry in self._world_spec.robots]
            if config.robot_name not in names:
                raise ConfigError(
                    f"~robot_name: world {self._world_spec.source} has no robot "
                    f"{config.robot_name!r} (robots: {', '.join(names) or 'none'})"
                )
            self._world_spec.robots = [
                dataclasses.replace(entry, model=_apply_overrides(entry.model, config))
                for entry in self._world_spec.robots
            ]
        self._seeds = np.random.default_rng(config.seed)
        self._time_offset = 0.0
        self.world: World
        self.episode: Episode
        self.step_count = 0
        if config.start_pose is not None:
            if len(config.start_pose) != 3:
                raise ConfigError(f"~start_pose must be [x, y, yaw], got {config.start_pose}")
            if self._world_spec is None:
                raise ConfigError("~start_pose is for a world file, not generated worlds")
        start = None if config.start_pose is None else tuple(config.start_pose)
        self.reset(seed=config.seed, keep_file_pose=True, start=start)

    # --- episode -----------------------------------------------------------------------------

    def reset(
        self,
        seed: Optional[int] = None,
        num_static: Optional[int] = None,
        num_moving: Optional[int] = None,
        min_goal_distance: Optional[float] = None,
        max_goal_distance: Optional[float] = None,
        arena_size: Optional[float] = None,
        keep_file_pose: bool = False,
        start: Optional[Tuple[float, float, float]] = None,
        goal: Optional[Tuple[float, float]] = None,
        family: Optional[str] = None,
    ) -> Episode:
        """A new world and episode; None keeps the configured value. Raises SimError.

        In world-file mode the start is sampled like the goal, unless `keep_file_pose`
        (the node's first world: the robot starts where the file puts it) or `start` is
        given; the goal is sampled unless `goal` is given. A given start or goal is checked:
        inside the world, and (the start) with the footprint clear of static geometry. A
        world with no random start/goal pair still loads with `keep_file_pose` (the goal is
        then the start: a task comes later from the caller). Generated worlds choose their
        own start and goal."""
        cfg = self.config
        if self._world_spec is None and (start is not None or goal is not None):
            raise ScenarioError("start/goal can be given for a world file, not a generated world")
        if seed is None:
            seed = int(self._seeds.integers(0, 2**31 - 1))
        scenario = ScenarioConfig(
            arena_size=cfg.arena_size if arena_size is None else arena_size,
            num_static=cfg.num_static_obstacles if num_static is None else num_static,
            num_moving=cfg.num_moving_obstacles if num_moving is None else num_moving,
            min_goal_distance=cfg.min_goal_distance
            if min_goal_distance is None
            else min_goal_distance,
            max_goal_distance=cfg.max_goal_distance
            if max_goal_distance is None
            else max_goal_distance,
            physics_hz=cfg.physics_hz,
            family=cfg.family if family is None else family,
        )
        if self._world_spec is None:
            generated = generate_scenario(scenario, self.model, seed, robot_name=cfg.robot_name)
            world, start, goal, world_id = (
                generated.world,
                generated.start,
                generated.goal,
                generated.world_id,
            )
        else:
            world, robots = self._world_spec.build(seed)
            robot = robots[cfg.robot_name]
            extent = world_extent(world)
            if start is not None:
                start = _checked_start(world, robot.model, extent, start)
            if goal is not None:
                goal = _checked_goal(extent, goal)
            if start is None or goal is None:
                try:
                    sampled_start, sampled_goal = sample_start_goal(
                        world, robot.model, scenario, world.rng, bounds=extent
                    )
                except ScenarioError:
                    if not keep_file_pose or goal is not None:
                        raise
                    sampled_start, sampled_goal = robot.pose, robot.pose[:2]
                if start is None:
                    start = robot.pose if keep_file_pose else sampled_start
                if goal is None:
                    goal = sampled_goal
            robot.set_pose(*start)
            world_id = f"{os.path.basename(self._world_spec.source)}#seed={seed}"
        if hasattr(self, "world"):
            # Published time never runs backwards across episodes (a new world starts at 0):
            # the next episode begins one control period after the last one ended, so tf
            # buffers, rospy timers and costmaps downstream see an ordinary clock.
            self._time_offset = self.time + self.config.control_period
        self.world = world
        self.robot = world.robots[cfg.robot_name]
        self.drive = self.robot.get_plugin(DiffDrive)
        self.lidars: List[Lidar] = [p for p in self.robot.plugins.values() if isinstance(p, Lidar)]
        self.step_count = 0
        self.episode = Episode(
            start=tuple(start), goal=tuple(goal[:2]), world_id=world_id, seed=seed
        )
        # A freshly reset world already has a scan to show (and to build the first map from).
        self.last_report = self._initial_report()
        return self.episode

    def _initial_report(self) -> StepReport:
        readings = {self.robot.name: {lidar.name: [lidar.scan()] for lidar in self.lidars}}
        return StepReport(time=self.world.time, collisions=[], readings=readings)

    def step(self) -> StepReport:
        """Advance one control period."""
        report = self.world.step(self.config.control_period)
        self.step_count += 1
        self.last_report = report
        return report

    def command(self, v: float, w: float) -> bool:
        """Latest velocity command, stamped now; True if clamped. CommandError on NaN/Inf."""
        return self.drive.command(v, w, stamp=self.world.time)

    def stop(self) -> None:
        self.drive.command(0.0, 0.0, stamp=self.world.time)

    # --- state -------------------------------------------------------------------------------

    @property
    def time(self) -> float:
        """Published sim time: monotonic over the whole run (see `stamp`)."""
        return self.stamp(self.world.time)

    def stamp(self, world_time: float) -> float:
        """A time of the current world (World.time, readings) as published sim time."""
        return self._time_offset + world_time

    @property
    def control_period(self) -> float:
        return self.config.control_period

    @property
    def robot_name(self) -> str:
        return self.robot.name

    @property
    def world_id(self) -> str:
        return self.episode.world_id

    def robot_pose(self) -> Tuple[float, float, float]:
        return self.robot.pose

    def robot_velocity(self) -> Tuple[float, float]:
        return self.robot.velocity

    def laser_readings(self, report: StepReport) -> List[LaserReading]:
        """This robot's scans of a step, oldest first."""
        per_plugin = report.readings.get(self.robot.name, {})
        scans = [r for lidar in self.lidars for r in per_plugin.get(lidar.name, [])]
        return sorted(scans, key=lambda reading: reading.stamp)

    @property
    def scan_period(self) -> float:
        rate = self.lidars[0].config.update_rate if self.lidars else 0.0
        return 1.0 / rate if rate > 0 else self.config.control_period

    def sensor_frames(self) -> List[Tuple[str, Tuple[float, float, float]]]:
        """(frame, offset x, y, yaw in the base frame) of each lidar."""
        return [(lidar.config.frame, tuple(lidar.config.offset)) for lidar in self.lidars]

    def bounds(self) -> Tuple[float, float, float, float]:
        return world_extent(self.world)

    def rasterize(self, resolution: float) -> Tuple[np.ndarray, Tuple[float, float]]:
        """The static world as an occupancy grid (0 free, 100 occupied) and its origin."""
        xmin, ymin, xmax, ymax = self.bounds()
        width = max(1, math.ceil((xmax - xmin) / resolution))
        height = max(1, math.ceil((ymax - ymin) / resolution))
        origin = (xmin, ymin)
        return self.world.rasterize(resolution, origin, width, height), origin

    def footprint_radius(self) -> float:
        footprint = self.model.footprint
        if isinstance(footprint, CircleFootprint):
            return footprint.radius
        return self.model.bounding_radius


def _checked_start(
    world: World, model: RobotModel, extent, start: Tuple[float, float, float]
) -> Tuple[float, float, float]:
    """A task's start pose, or ScenarioError naming why the robot cannot stand there."""
    x, y, yaw = (float(v) for v in start)
    if not all(math.isfinite(v) for v in (x, y, yaw)):
        raise ScenarioError(f"start ({x}, {y}, {yaw}) is not finite")
    _check_inside(extent, (x, y), "start")
    radius = (
        model.footprint.radius
        if isinstance(model.footprint, CircleFootprint)
        else model.bounding_radius
    )
    clearance = world.clearance(x, y, robots=False)
    if clearance < radius:
        raise ScenarioError(
            f"start ({x:g}, {y:g}) is in collision: the nearest obstacle is {max(clearance, 0):.3f}"
            f" m from the centre, the footprint radius is {radius:g} m"
        )
    return (x, y, yaw)


def _checked_goal(extent, goal: Tuple[float, float]) -> Tuple[float, float]:
    x, y = (float(v) for v in goal[:2])
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ScenarioError(f"goal ({x}, {y}) is not finite")
    _check_inside(extent, (x, y), "goal")
    return (x, y)


def _check_inside(extent, point: Tuple[float, float], what: str) -> None:
    xmin, ymin, xmax, ymax = extent
    x, y = point
    if not (xmin <= x <= xmax and ymin <= y <= ymax):
        raise ScenarioError(
            f"{what} ({x:g}, {y:g}) is outside the world "
            f"[{xmin:g}, {xmax:g}] x [{ymin:g}, {ymax:g}]"
        )


def world_extent(world: World) -> Tuple[float, float, float, float]:
    """xmin, ymin, xmax, ymax of a world: its declared bounds, else its static geometry's."""
    if world.bounds is not None:
        return tuple(world.bounds)
    geometry = world.static_geometry()
    points = list(geometry.polygons)
    for cx, cy, r in geometry.circles:
        points.append(np.array([[cx - r, cy - r], [cx + r, cy + r]]))
    if not points:
        raise ConfigError("the world has neither bounds nor static geometry to size it")
    stacked = np.vstack(points)
    low, high = stacked.min(axis=0), stacked.max(axis=0)
    return (float(low[0]), float(low[1]), float(high[0]), float(high[1]))


def _apply_overrides(model: RobotModel, config: SimulationConfig) -> RobotModel:
    """The model with the lidar/drive settings that parameters override."""
    lidar_overrides = {
        "beams": config.lidar_beams,
        "range_max": config.lidar_range_max,
        "noise_std": config.lidar_noise_std,
        "update_rate": config.lidar_update_rate,
    }
    lidar_overrides = {k: v for k, v in lidar_overrides.items() if v is not None}
    drive_overrides = {} if config.cmd_timeout is None else {"cmd_timeout": config.cmd_timeout}
    specs = []
    for spec in model.plugins:
        changes = {"lidar": lidar_overrides, "diff_drive": drive_overrides}.get(spec.type, {})
        if changes:
            try:
                spec = PluginSpec(spec.type, spec.name, dataclasses.replace(spec.config, **changes))
            except ConfigError as exc:
                raise ConfigError(f"~lidar/drive override: {exc}") from None
        specs.append(spec)
    return dataclasses.replace(model, plugins=specs)
