"""Simulator plugins with flatland-style hooks: diff drive, lidar, moving obstacles.

A plugin is named by `type:` in a model (or world) YAML and configured by a typed
dataclass; the world calls only the hooks a plugin overrides, because the
per-substep hooks run ten times per control period and must stay tiny.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, ClassVar, Dict, List, Optional, Tuple, Type

import numpy as np
from Box2D import b2

from box2d_sim.config import check, load_dataclass
from box2d_sim.errors import CommandError, ConfigError, ScenarioError
from box2d_sim.lidar import (
    as_float32,
    beam_angles,
    circles_ahead,
    front_facing,
    ray_circle_ranges,
    ray_segment_ranges,
    scan_geometry,
    segments_ahead,
)

if TYPE_CHECKING:
    from box2d_sim.world import Robot, World

__all__ = [
    "PLUGIN_TYPES",
    "DiffDrive",
    "DiffDriveConfig",
    "LaserReading",
    "Lidar",
    "LidarConfig",
    "MovingObstacles",
    "MovingObstaclesConfig",
    "OdometryReading",
    "Plugin",
    "PluginSpec",
    "cast_rays_box2d",
    "make_plugin",
    "plugin_spec_from_dict",
    "register_plugin",
]

PLUGIN_TYPES: Dict[str, Type[Plugin]] = {}


def register_plugin(type_name: str) -> Callable[[Type[Plugin]], Type[Plugin]]:
    """Class decorator: make a plugin available as `type: <type_name>` in YAML."""

    def decorate(cls: Type[Plugin]) -> Type[Plugin]:
        cls.type_name = type_name
        PLUGIN_TYPES[type_name] = cls
        return cls

    return decorate


@dataclass
class PluginSpec:
    """A validated plugin entry of a model: instantiated afresh for every robot."""

    type: str
    name: str
    config: Any


def plugin_spec_from_dict(data: Any, where: str) -> PluginSpec:
    """Validate one `{type: ..., name: ..., <config keys>}` entry."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping with a 'type' key")
    data = dict(data)
    type_name = data.pop("type", None)
    if type_name not in PLUGIN_TYPES:
        known = ", ".join(sorted(PLUGIN_TYPES))
        raise ConfigError(f"{where}.type: unknown plugin type {type_name!r} (known: {known})")
    name = data.pop("name", type_name)
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{where}.name: expected a non-empty string")
    cls = PLUGIN_TYPES[type_name]
    return PluginSpec(type_name, name, load_dataclass(cls.Config, data, where))


def make_plugin(spec: PluginSpec) -> Plugin:
    return PLUGIN_TYPES[spec.type](spec.name, copy.deepcopy(spec.config))


class Plugin:
    """Base plugin. `robot` is None for world-level plugins."""

    type_name: ClassVar[str] = ""
    Config: ClassVar[type]

    def __init__(self, name: str, config: Any) -> None:
        self.name = name
        self.config = config
        self.readings: list = []  # filled during a step, reported in StepReport
        self.world: Optional[World] = None
        self.robot: Optional[Robot] = None

    def on_initialize(self, world: World, robot: Optional[Robot]) -> None:
        self.world = world
        self.robot = robot

    def before_physics_step(self, dt: float) -> None:
        """Before each physics substep of `dt` seconds (world.time is its start)."""

    def after_physics_step(self, dt: float) -> None:
        """After each physics substep (world.time is its end)."""

    def after_world_step(self, dt: float) -> None:
        """Once at the end of `World.step(dt)`."""

    def on_teleport(self) -> None:
        """The robot was placed somewhere else; forget motion state."""


# --------------------------------------------------------------------- diff drive
@dataclass
class DiffDriveConfig:
    """Limits and odometry noise of the differential drive."""

    max_linear: float = 1.0  # m/s
    min_linear: float = 0.0  # m/s; 0 = no reverse
    max_angular: float = 1.5  # rad/s, symmetric
    max_linear_accel: float = 1.0  # m/s^2
    max_angular_accel: float = 3.0  # rad/s^2
    cmd_timeout: float = 0.5  # s of sim time; afterwards the base stops hard
    pose_noise_std: Tuple[float, float, float] = (0.0, 0.0, 0.0)  # odometry x, y, yaw
    twist_noise_std: Tuple[float, float] = (0.0, 0.0)  # odometry v, w
    odom_frame: str = "odom"
    base_frame: str = "base_link"

    def __post_init__(self) -> None:
        check(self.max_linear >= self.min_linear, "max_linear", "must be >= min_linear")
        check(self.max_angular >= 0, "max_angular", "must be >= 0")
        check(self.max_linear_accel > 0, "max_linear_accel", "must be > 0")
        check(self.max_angular_accel > 0, "max_angular_accel", "must be > 0")
        check(self.cmd_timeout > 0, "cmd_timeout", "must be > 0")
        check(min(self.pose_noise_std) >= 0, "pose_noise_std", "must be >= 0")
        check(min(self.twist_noise_std) >= 0, "twist_noise_std", "must be >= 0")


@dataclass
class OdometryReading:
    stamp: float
    frame: str
    child_frame: str
    pose: Tuple[float, float, float]  # x, y, yaw in the world (odom = map here)
    twist: Tuple[float, float]  # v, w in the body frame


@register_plugin("diff_drive")
class DiffDrive(Plugin):
    """Differential drive: (v, w) commands with clamping, acceleration limits, timeout.

    Timeout policy: a command is in force while `world.time - stamp < cmd_timeout`;
    after that the base stops at once (no deceleration ramp), so a killed planner leaves
    the robot standing within `cmd_timeout` of its last command whatever the speed.
    """

    Config = DiffDriveConfig
    config: DiffDriveConfig

    def __init__(self, name: str, config: DiffDriveConfig) -> None:
        super().__init__(name, config)
        self.v = 0.0
        self.w = 0.0
        self.target = (0.0, 0.0)
        self.last_stamp = -math.inf
        self.timed_out = True
        self._body = None

    def on_initialize(self, world: World, robot: Optional[Robot]) -> None:
        if robot is None:
            raise ConfigError(f"{self.name}: diff_drive belongs to a robot model")
        super().on_initialize(world, robot)
        self._body = robot.body

    def command(self, v: float, w: float, stamp: Optional[float] = None) -> bool:
        """Set the target (v, w); returns True when it had to be clamped to the limits."""
        v, w = float(v), float(w)
        stamp = self.world.time if stamp is None else float(stamp)
        if not (math.isfinite(v) and math.isfinite(w) and math.isfinite(stamp)):
            # Stop, then tell the caller: a NaN must never become motion.
            self.target = (0.0, 0.0)
            self.last_stamp = -math.inf
            raise CommandError(f"{self.name}: non-finite command v={v} w={w} stamp={stamp}")
        cfg = self.config
        cv = min(max(v, cfg.min_linear), cfg.max_linear)
        cw = min(max(w, -cfg.max_angular), cfg.max_angular)
        self.target = (cv, cw)
        self.last_stamp = stamp
        return cv != v or cw != w

    def before_physics_step(self, dt: float) -> None:
        cfg = self.config
        if self.world.time - self.last_stamp >= cfg.cmd_timeout - 1e-9:
            self.v = self.w = 0.0
            self.timed_out = True
        else:
            self.timed_out = False
            tv, tw = self.target
            dv_max = cfg.max_linear_accel * dt
            dw_max = cfg.max_angular_accel * dt
            self.v += min(max(tv - self.v, -dv_max), dv_max)
            self.w += min(max(tw - self.w, -dw_max), dw_max)
        body = self._body
        # Heading at mid-substep: Box2D moves in a straight line per substep, and the
        # midpoint chord follows the true diff-drive arc to second order.
        yaw = body.angle + 0.5 * self.w * dt
        body.linearVelocity = (self.v * math.cos(yaw), self.v * math.sin(yaw))
        body.angularVelocity = self.w

    def after_world_step(self, dt: float) -> None:
        self.readings.append(self.odometry())

    def odometry(self) -> OdometryReading:
        """Ground-truth pose and body twist, plus the configured Gaussian noise."""
        pose = self.robot.pose
        twist = self.robot.velocity
        cfg = self.config
        rng = self.world.rng
        if any(cfg.pose_noise_std):
            pose = tuple(float(p + rng.normal(0.0, s)) for p, s in zip(pose, cfg.pose_noise_std))
        if any(cfg.twist_noise_std):
            twist = tuple(float(t + rng.normal(0.0, s)) for t, s in zip(twist, cfg.twist_noise_std))
        return OdometryReading(self.world.time, cfg.odom_frame, cfg.base_frame, pose, twist)

    def on_teleport(self) -> None:
        self.v = self.w = 0.0
        self.target = (0.0, 0.0)
        self.last_stamp = -math.inf
        self.timed_out = True


# --------------------------------------------------------------------- lidar
@dataclass
class LidarConfig:
    """A planar laser scanner; angles follow sensor_msgs/LaserScan."""

    frame: str = "laser"
    offset: Tuple[float, float, float] = (0.0, 0.0, 0.0)  # x, y, yaw in the robot frame
    fov: float = math.pi  # rad, centred on the laser's x axis
    beams: int = 360
    range_min: float = 0.05  # m
    range_max: float = 10.0  # m
    update_rate: float = 5.0  # Hz; 0 = one scan at the end of every World.step
    noise_std: float = 0.0  # m, Gaussian on hits

    def __post_init__(self) -> None:
        check(0 < self.fov <= 2 * math.pi, "fov", "must be in (0, 2*pi]")
        check(self.beams >= 2, "beams", "must be >= 2")
        check(self.range_min >= 0, "range_min", "must be >= 0")
        check(self.range_max > self.range_min, "range_max", "must be > range_min")
        check(math.isfinite(self.range_max), "range_max", "must be finite")
        check(
            self.update_rate >= 0 and math.isfinite(self.update_rate), "update_rate", "must be >= 0"
        )
        check(self.noise_std >= 0, "noise_std", "must be >= 0")


@dataclass
class LaserReading:
    stamp: float
    frame: str
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: np.ndarray  # float32, +inf where nothing is within range_max
    laser_pose: Tuple[float, float, float]  # x, y, yaw in the world

    @property
    def angle_max(self) -> float:
        return self.angle_min + (len(self.ranges) - 1) * self.angle_increment


@register_plugin("lidar")
class Lidar(Plugin):
    """Vectorised 2-D lidar over static geometry, moving obstacles and other robots."""

    Config = LidarConfig
    config: LidarConfig

    def __init__(self, name: str, config: LidarConfig) -> None:
        super().__init__(name, config)
        self._angle_min, self._increment = scan_geometry(config.fov, config.beams)
        self._angles = beam_angles(config.fov, config.beams)
        # The range limits as the LaserScan message carries them (float32), for the same
        # reason as the angles (see lidar.scan_geometry).
        self._range_min = as_float32(config.range_min)
        self._range_max = as_float32(config.range_max)
        self._scans = 0
        self._t0 = 0.0

    def on_initialize(self, world: World, robot: Optional[Robot]) -> None:
        if robot is None:
            raise ConfigError(f"{self.name}: lidar belongs to a robot model")
        super().on_initialize(world, robot)
        self._t0 = world.time
        self._scans = 0

    def after_physics_step(self, dt: float) -> None:
        if self.config.update_rate <= 0:
            return
        period = 1.0 / self.config.update_rate
        now = self.world.time
        if now + 1e-9 >= self._t0 + (self._scans + 1) * period:
            self.readings.append(self.scan())
            # Catch up without drift when the rate exceeds the physics rate.
            self._scans = math.floor((now + 1e-9 - self._t0) / period)

    def after_world_step(self, dt: float) -> None:
        if self.config.update_rate <= 0:
            self.readings.append(self.scan())

    def laser_pose(self) -> Tuple[float, float, float]:
        x, y, yaw = self.robot.pose
        ox, oy, oyaw = self.config.offset
        c, s = math.cos(yaw), math.sin(yaw)
        return (x + c * ox - s * oy, y + s * ox + c * oy, yaw + oyaw)

    def scan(self) -> LaserReading:
        """Take a scan now (also used for the first observation after a reset)."""
        cfg = self.config
        world = self.world
        lx, ly, lyaw = self.laser_pose()
        origin = (lx, ly)
        angles = self._angles + lyaw
        cos_a = np.cos(angles)
        sin_a = np.sin(angles)

        geo = world.static_geometry()
        starts, edges, normals = geo.starts, geo.edges, geo.normals
        circles = [geo.circles, world.moving_circles()]
        for other in world.robots.values():
            if other is self.robot:
                continue  # a lidar never sees its own footprint
            circle, poly = other.footprint_world()
            if circle is not None:
                circles.append(circle[None, :])
            else:
                o_edges = np.roll(poly, -1, axis=0) - poly
                o_norm = np.column_stack([o_edges[:, 1], -o_edges[:, 0]])
                starts = np.concatenate([starts, poly])
                edges = np.concatenate([edges, o_edges])
                normals = np.concatenate([normals, o_norm])
        visible = front_facing(origin, starts, normals)
        all_circles = np.concatenate(circles)
        if cfg.fov <= math.pi:
            # No beam points backwards: shapes wholly behind the laser are skipped (they
            # could not be hit, and the ranges stay exactly what the full test gives).
            axis = (math.cos(lyaw), math.sin(lyaw))
            visible &= segments_ahead(origin, axis, starts, edges)
            all_circles = all_circles[circles_ahead(origin, axis, all_circles)]
        ranges = ray_segment_ranges(
            origin, cos_a, sin_a, starts[visible], edges[visible], self._range_max
        )
        if all_circles.shape[0]:
            np.minimum(
                ranges,
                ray_circle_ranges(
                    origin, cos_a, sin_a, all_circles[:, :2], all_circles[:, 2], self._range_max
                ),
                out=ranges,
            )
        hit = np.isfinite(ranges)
        if cfg.noise_std > 0:
            # Always one draw per beam, so the stream does not depend on what was hit.
            ranges = ranges + world.rng.normal(0.0, cfg.noise_std, ranges.shape[0])
        ranges[hit] = np.clip(ranges[hit], self._range_min, self._range_max)
        ranges[~hit] = np.inf
        return LaserReading(
            stamp=world.time,
            frame=cfg.frame,
            angle_min=self._angle_min,
            angle_increment=self._increment,
            range_min=self._range_min,
            range_max=self._range_max,
            ranges=ranges.astype(np.float32),
            laser_pose=(lx, ly, lyaw),
        )


class _ClosestHit(b2.rayCastCallback):
    def __init__(self, exclude: Optional[str]) -> None:
        super().__init__()
        self.exclude = exclude
        self.fraction = math.inf
        self.normal = (math.nan, math.nan)

    def ReportFixture(self, fixture, point, normal, fraction):
        if self.exclude is not None and fixture.body.userData.name == self.exclude:
            return -1.0  # ignore this fixture, keep going
        if fraction < self.fraction:
            self.fraction = fraction
            self.normal = (float(normal[0]), float(normal[1]))
        return fraction  # clip the ray to this hit


def cast_rays_box2d(
    world: World,
    origin: Tuple[float, float],
    angles: np.ndarray,
    range_max: float,
    exclude_robot: Optional[str] = None,
    refine: bool = True,
    normals: Optional[np.ndarray] = None,
) -> np.ndarray:
    """Reference ray cast with Box2D's `world.RayCast` (slow; for tests).

    Misses are +inf. When `normals` (an (N, 2) array) is given, it receives the surface
    normal Box2D reports at each hit (NaN on misses): float32 error grows as
    1 / cos(incidence), so tests need it to judge grazing rays.

    Box2D computes in float32 and its circle test cancels badly on long rays (errors of
    1e-4 m on a 10 m ray). With `refine`, each hit is cast again over a short ray that
    starts 0.1 m before the first estimate (still free space), which brings Box2D's own
    answer to float32 rounding of the true range.
    """
    out = np.full(len(angles), np.inf)
    for i, a in enumerate(angles):
        c, s = math.cos(a), math.sin(a)
        t, n = _box2d_first_hit(world, origin, c, s, 0.0, range_max, exclude_robot)
        if refine and math.isfinite(t):
            start = max(0.0, t - 0.1)
            end = min(t + 0.1, range_max)
            t2, n2 = _box2d_first_hit(world, origin, c, s, start, end, exclude_robot)
            if math.isfinite(t2):
                t, n = t2, n2
        out[i] = t
        if normals is not None:
            normals[i] = n
    return out


def _box2d_first_hit(
    world: World,
    origin: Tuple[float, float],
    c: float,
    s: float,
    t0: float,
    t1: float,
    exclude: Optional[str],
) -> Tuple[float, Tuple[float, float]]:
    cb = _ClosestHit(exclude)
    p0 = (origin[0] + t0 * c, origin[1] + t0 * s)
    p1 = (origin[0] + t1 * c, origin[1] + t1 * s)
    world.b2world.RayCast(cb, p0, p1)
    if not math.isfinite(cb.fraction):
        return math.inf, cb.normal
    return t0 + cb.fraction * (t1 - t0), cb.normal


# --------------------------------------------------------------------- moving obstacles
@dataclass
class MovingObstaclesConfig:
    """People-like discs walking straight between random waypoints."""

    count: int = 0
    radius: float = 0.25  # m
    speed: Tuple[float, float] = (0.3, 1.0)  # m/s, drawn uniformly per leg
    bounds: Optional[Tuple[float, float, float, float]] = None  # xmin, ymin, xmax, ymax
    margin: float = 0.1  # m of free space around a spawn point
    name_prefix: str = "person"

    def __post_init__(self) -> None:
        check(self.count >= 0, "count", "must be >= 0")
        check(self.radius > 0, "radius", "must be > 0")
        check(0 < self.speed[0] <= self.speed[1], "speed", "needs 0 < min <= max")
        check(self.margin >= 0, "margin", "must be >= 0")
        if self.bounds is not None:
            b = self.bounds
            check(b[2] > b[0] and b[3] > b[1], "bounds", "needs xmin < xmax and ymin < ymax")


_SPAWN_ATTEMPTS = 500
_WAYPOINT_ATTEMPTS = 30


@register_plugin("moving_obstacles")
class MovingObstacles(Plugin):
    """World plugin: kinematic discs, each leg timed to end exactly on a substep.

    A leg's velocity is chosen so the disc lands on its waypoint after a whole number of
    substeps; the hook then does one integer comparison per substep until the next
    arrival. Waypoints are drawn in free space, but a leg may cross static obstacles
    (kinematic bodies pass through them): people here are targets, not agents.
    """

    Config = MovingObstaclesConfig
    config: MovingObstaclesConfig

    def __init__(self, name: str, config: MovingObstaclesConfig) -> None:
        super().__init__(name, config)
        self.bodies: List[Any] = []
        self._arrive: List[int] = []
        self._next_event = 0
        self._bounds = (0.0, 0.0, 0.0, 0.0)

    def on_initialize(self, world: World, robot: Optional[Robot]) -> None:
        if robot is not None:
            raise ConfigError(f"{self.name}: moving_obstacles is a world plugin")
        super().on_initialize(world, robot)
        cfg = self.config
        bounds = cfg.bounds if cfg.bounds is not None else world.bounds
        if bounds is None and cfg.count > 0:
            raise ConfigError(f"{self.name}.bounds: required (the world has no bounds)")
        if bounds is None:
            return
        r = cfg.radius
        self._bounds = (bounds[0] + r, bounds[1] + r, bounds[2] - r, bounds[3] - r)
        if self._bounds[0] > self._bounds[2] or self._bounds[1] > self._bounds[3]:
            raise ScenarioError(f"{self.name}: bounds {bounds} too small for radius {r}")
        for i in range(cfg.count):
            pos = self._spawn_point(i)
            self.bodies.append(world.add_moving_disc(f"{cfg.name_prefix}_{i}", pos, r))
            self._arrive.append(0)
        for i in range(cfg.count):
            self._new_leg(i)
        self._update_next_event()

    def _spawn_point(self, index: int) -> Tuple[float, float]:
        cfg = self.config
        need = cfg.radius + cfg.margin
        taken = self.world.moving_circles()
        for _ in range(_SPAWN_ATTEMPTS):
            x, y = self._uniform()
            if self.world.clearance(x, y, robots=True) < need:
                continue
            if (
                taken.shape[0]
                and np.min(np.hypot(taken[:, 0] - x, taken[:, 1] - y) - taken[:, 2]) < need
            ):
                continue
            return (x, y)
        raise ScenarioError(
            f"{self.name}: cannot place moving obstacle {index} of radius {cfg.radius} "
            f"in free space after {_SPAWN_ATTEMPTS} attempts"
        )

    def _uniform(self) -> Tuple[float, float]:
        x0, y0, x1, y1 = self._bounds
        p = self.world.rng.uniform((x0, y0), (x1, y1))
        return (float(p[0]), float(p[1]))

    def _new_leg(self, i: int) -> None:
        world = self.world
        body = self.bodies[i]
        wp = self._uniform()
        for _ in range(_WAYPOINT_ATTEMPTS):
            if world.clearance(wp[0], wp[1], robots=False) >= self.config.radius:
                break
            wp = self._uniform()
        lo, hi = self.config.speed
        speed = float(world.rng.uniform(lo, hi))
        pos = body.position
        dx, dy = wp[0] - pos[0], wp[1] - pos[1]
        h = world.substep_dt
        n = max(1, math.ceil(math.hypot(dx, dy) / (speed * h)))
        body.linearVelocity = (dx / (n * h), dy / (n * h))
        self._arrive[i] = world.substep_count + n

    def _update_next_event(self) -> None:
        self._next_event = min(self._arrive) if self._arrive else 2**62

    def before_physics_step(self, dt: float) -> None:
        k = self.world.substep_count
        if k < self._next_event:
            return
        for i, arrive in enumerate(self._arrive):
            if arrive <= k:
                self._new_leg(i)
        self._update_next_event()
