"""The simulated world: static obstacles, moving obstacles and robots over Box2D.

`World.step(dt)` is the whole simulation: fixed physics substeps with plugin hooks
around each, no wall clock anywhere, so the same seed and the same calls give the same
trajectories, scans and collisions. Gravity is zero: the world is seen from above.

Collisions are tracked by a contact listener (Python runs only when a contact begins or
ends) and a narrow-phase pass after every substep, so the touching state that is
reported is the one at the end of each substep rather than one substep late.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Dict, List, Optional, Sequence, Tuple, Type, TypeVar, Union

import numpy as np
from Box2D import b2

from box2d_sim.config import check
from box2d_sim.errors import ConfigError

if TYPE_CHECKING:
    from box2d_sim.plugins import Plugin, PluginSpec

__all__ = [
    "CircleFootprint",
    "Collision",
    "PolygonFootprint",
    "Robot",
    "RobotModel",
    "StaticGeometry",
    "StepReport",
    "World",
]

Pose = Tuple[float, float, float]
Point = Tuple[float, float]
P = TypeVar("P")

# Box2D's velocity/position solver iterations; the usual values, deterministic either way.
_VELOCITY_ITERATIONS = 8
_POSITION_ITERATIONS = 3
# Box2D (pybox2d build) limit on polygon vertices.
_MAX_POLYGON_VERTICES = 16

STATIC = "static"
MOVING = "moving"
ROBOT = "robot"


@dataclass(frozen=True)
class CircleFootprint:
    """A round robot footprint centred on base_link."""

    radius: float

    def __post_init__(self) -> None:
        check(self.radius > 0.0 and math.isfinite(self.radius), "radius", "must be > 0")

    @property
    def bounding_radius(self) -> float:
        return self.radius


@dataclass(frozen=True)
class PolygonFootprint:
    """A convex polygon footprint in the base_link frame (x forward)."""

    points: Tuple[Tuple[float, float], ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "points", _convex_ccw(self.points, "points"))

    @property
    def bounding_radius(self) -> float:
        return max(math.hypot(x, y) for x, y in self.points)


Footprint = Union[CircleFootprint, PolygonFootprint]


@dataclass
class RobotModel:
    """What a model YAML describes: footprint plus the plugins every instance gets."""

    footprint: Footprint
    plugins: List[PluginSpec] = field(default_factory=list)
    source: str = "<dict>"

    @property
    def bounding_radius(self) -> float:
        return self.footprint.bounding_radius


@dataclass
class Collision:
    """A robot touched something during a step; `point` is a world contact point."""

    robot: str
    hit: str
    point: Point


@dataclass
class StepReport:
    """What happened during one `World.step`."""

    time: float
    collisions: List[Collision]
    # robot name -> plugin name -> readings produced during this step, oldest first
    readings: Dict[str, Dict[str, list]]


def first_edge_indices(polygons: List[np.ndarray]) -> np.ndarray:
    """Index of each polygon's first edge among all polygons' edges, in order (int64)."""
    sizes = [p.shape[0] for p in polygons]
    return np.cumsum([0, *sizes[:-1]])[: len(sizes)].astype(np.int64)


@dataclass
class StaticGeometry:
    """Static world geometry as flat numpy arrays (what the lidar and the raster need).

    Polygon edges run counter-clockwise, `normals` point out of their polygon.
    """

    starts: np.ndarray  # (N, 2) edge start points
    edges: np.ndarray  # (N, 2) edge vectors (end - start)
    normals: np.ndarray  # (N, 2) outward unit normals
    circles: np.ndarray  # (M, 3) x, y, radius
    polygons: List[np.ndarray]  # each (K, 2) world vertices, counter-clockwise
    polygon_starts: Optional[np.ndarray] = None
    """Index of each polygon's first edge in `starts` (for per-polygon reductions); derived
    from `polygons` when not given."""

    def __post_init__(self) -> None:
        if self.polygon_starts is None:
            self.polygon_starts = first_edge_indices(self.polygons)

    def segments(self) -> np.ndarray:
        """(N, 4) array of x0, y0, x1, y1."""
        return np.hstack([self.starts, self.starts + self.edges])


class _Tag:
    """userData of every body: its name and what kind of thing it is."""

    __slots__ = ("kind", "name")

    def __init__(self, name: str, kind: str) -> None:
        self.name = name
        self.kind = kind


class _ContactTracker(b2.contactListener):
    """Keeps the set of currently touching robot contacts, updated only on events."""

    def __init__(self) -> None:
        super().__init__()
        # (fixture serial, fixture serial, robot-is-A) -> (robot name, other name, contact)
        self.active: Dict[Tuple[int, int, bool], Tuple[str, str, object]] = {}

    def BeginContact(self, contact):
        fa, fb = contact.fixtureA, contact.fixtureB
        ta, tb = fa.body.userData, fb.body.userData
        if ta.kind == ROBOT:
            self.active[(fa.userData, fb.userData, True)] = (ta.name, tb.name, contact)
        if tb.kind == ROBOT:
            self.active[(fa.userData, fb.userData, False)] = (tb.name, ta.name, contact)

    def EndContact(self, contact):
        key_a = contact.fixtureA.userData
        key_b = contact.fixtureB.userData
        self.active.pop((key_a, key_b, True), None)
        self.active.pop((key_a, key_b, False), None)


class Robot:
    """A diff-drive robot: a dynamic Box2D body plus its plugins (drive, sensors)."""

    def __init__(self, world: World, name: str, model: RobotModel, body: b2.body) -> None:
        self.world = world
        self.name = name
        self.model = model
        self.body = body
        self.plugins: Dict[str, Plugin] = {}

    @property
    def pose(self) -> Pose:
        pos = self.body.position
        return (float(pos[0]), float(pos[1]), float(self.body.angle))

    @property
    def velocity(self) -> Tuple[float, float]:
        """(v, w) of the body as Box2D integrated it.

        v is the speed signed by the heading: the drive aims each substep's velocity at
        the mid-substep heading, so projecting onto the end heading would read low.
        """
        vel = self.body.linearVelocity
        yaw = self.body.angle
        speed = math.hypot(vel[0], vel[1])
        if vel[0] * math.cos(yaw) + vel[1] * math.sin(yaw) < 0.0:
            speed = -speed
        return (float(speed), float(self.body.angularVelocity))

    def set_pose(self, x: float, y: float, yaw: float) -> None:
        """Teleport with zero velocity; plugins forget their motion state."""
        self.body.position = (x, y)
        self.body.angle = yaw
        self.body.linearVelocity = (0.0, 0.0)
        self.body.angularVelocity = 0.0
        self.body.awake = True
        for plugin in self.plugins.values():
            plugin.on_teleport()

    def get_plugin(self, cls: Type[P]) -> P:
        """The first plugin of class `cls` (e.g. DiffDrive, Lidar); KeyError if none."""
        for plugin in self.plugins.values():
            if isinstance(plugin, cls):
                return plugin
        raise KeyError(f"robot {self.name!r} has no {cls.__name__} plugin")

    def footprint_world(self) -> Tuple[Optional[np.ndarray], Optional[np.ndarray]]:
        """(circle (3,) or None, polygon vertices (K, 2) or None) in the world frame."""
        x, y, yaw = self.pose
        fp = self.model.footprint
        if isinstance(fp, CircleFootprint):
            return np.array([x, y, fp.radius]), None
        c, s = math.cos(yaw), math.sin(yaw)
        pts = np.asarray(fp.points, dtype=np.float64)
        world_pts = np.column_stack(
            [x + c * pts[:, 0] - s * pts[:, 1], y + s * pts[:, 0] + c * pts[:, 1]]
        )
        return None, world_pts


class World:
    """Box2D world with gravity 0, stepped only by `step(dt)`.

    `rng` is the one source of randomness (sensor noise, people's waypoints, spawns).
    """

    def __init__(self, seed: int = 0, physics_hz: float = 50.0) -> None:
        if not (physics_hz > 0.0 and math.isfinite(physics_hz)):
            raise ValueError(f"physics_hz must be > 0, got {physics_hz}")
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.physics_hz = float(physics_hz)
        self.substep_dt = 1.0 / self.physics_hz
        self.substep_count = 0
        self.time = 0.0
        self.bounds: Optional[Tuple[float, float, float, float]] = None
        self.robots: Dict[str, Robot] = {}
        self.plugins: List[Plugin] = []
        self._b2 = b2.world(gravity=(0.0, 0.0), doSleep=False)
        self._tracker = _ContactTracker()
        self._b2.contactListener = self._tracker
        self._names: Dict[str, b2.body] = {}
        self._serial = 0
        self._static_cache: Optional[StaticGeometry] = None
        # rasterize() results by (resolution, origin, size), dropped with the static cache.
        self._raster_cache: Dict[Tuple[float, float, float, int, int], np.ndarray] = {}
        self._moving: List[Tuple[b2.body, float]] = []
        self._hooks_dirty = True
        self._before: list = []
        self._after: list = []
        self._end: list = []
        self._step_hits: Dict[Tuple[str, str], Point] = {}

    # ----------------------------------------------------------------- building
    @property
    def b2world(self) -> b2.world:
        return self._b2

    def _new_body(self, name: str, kind: str, body_type: str, **kwargs) -> b2.body:
        if name in self._names:
            raise ConfigError(f"duplicate body name {name!r}")
        create = {
            STATIC: self._b2.CreateStaticBody,
            MOVING: self._b2.CreateKinematicBody,
            ROBOT: self._b2.CreateDynamicBody,
        }[body_type]
        body = create(**kwargs)
        body.userData = _Tag(name, kind)
        self._names[name] = body
        return body

    def _fixture(self, body: b2.body, shape, **kwargs) -> None:
        self._serial += 1
        body.CreateFixture(shape=shape, userData=self._serial, friction=0.0, **kwargs)
        if body.type == b2.staticBody:
            self._static_cache = None
            self._raster_cache.clear()

    def add_box(self, name: str, center: Point, size: Point, angle: float = 0.0) -> None:
        """Static box with full side lengths `size` centred at `center`."""
        check(size[0] > 0 and size[1] > 0, f"{name}.size", "sides must be > 0")
        body = self._new_body(name, STATIC, STATIC, position=tuple(center), angle=angle)
        self._fixture(body, b2.polygonShape(box=(0.5 * size[0], 0.5 * size[1])))

    def add_circle(self, name: str, center: Point, radius: float) -> None:
        check(radius > 0, f"{name}.radius", "must be > 0")
        body = self._new_body(name, STATIC, STATIC, position=tuple(center))
        self._fixture(body, b2.circleShape(radius=radius))

    def add_polygon(self, name: str, vertices: Sequence[Point]) -> None:
        """Static convex polygon (world coordinates); non-convex ones are rejected."""
        pts = _convex_ccw(vertices, f"{name}.vertices")
        body = self._new_body(name, STATIC, STATIC)
        self._fixture(body, b2.polygonShape(vertices=list(pts)))

    def add_wall(self, name: str, start: Point, end: Point, thickness: float = 0.05) -> None:
        """A thin box from `start` to `end` (centre line), `thickness` wide."""
        dx, dy = end[0] - start[0], end[1] - start[1]
        length = math.hypot(dx, dy)
        check(length > 0, f"{name}", "wall start and end coincide")
        check(thickness > 0, f"{name}.thickness", "must be > 0")
        center = (0.5 * (start[0] + end[0]), 0.5 * (start[1] + end[1]))
        self.add_box(name, center, (length, thickness), math.atan2(dy, dx))

    def add_occupancy(
        self,
        grid: np.ndarray,
        resolution: float,
        origin_xy: Point,
        name: str = "map",
    ) -> None:
        """Occupied cells (row 0 = lowest y) become static boxes, merged into rectangles.

        Runs of cells in a row become one box, and a run repeated in the rows above grows
        that box upward, so walls cost a few fixtures and few lidar edges.
        """
        grid = np.asarray(grid, dtype=bool)
        check(grid.ndim == 2, f"{name}", "occupancy grid must be 2-D")
        check(resolution > 0, f"{name}.resolution", "must be > 0")
        body = self._new_body(name, STATIC, STATIC)
        ox, oy = float(origin_xy[0]), float(origin_xy[1])
        for col0, row0, cols, rows in _merge_rectangles(grid):
            hx, hy = 0.5 * cols * resolution, 0.5 * rows * resolution
            cx, cy = ox + col0 * resolution + hx, oy + row0 * resolution + hy
            self._fixture(body, b2.polygonShape(box=(hx, hy, (cx, cy), 0.0)))

    def add_moving_disc(self, name: str, center: Point, radius: float) -> b2.body:
        """A kinematic disc (a person); its owner sets its velocity."""
        check(radius > 0, f"{name}.radius", "must be > 0")
        body = self._new_body(name, MOVING, MOVING, position=tuple(center))
        self._fixture(body, b2.circleShape(radius=radius))
        self._moving.append((body, float(radius)))
        return body

    def add_robot(self, name: str, model: RobotModel, pose: Pose = (0.0, 0.0, 0.0)) -> Robot:
        from box2d_sim.plugins import make_plugin

        body = self._new_body(
            name, ROBOT, ROBOT, position=(pose[0], pose[1]), angle=pose[2], fixedRotation=False
        )
        body.sleepingAllowed = False
        fp = model.footprint
        if isinstance(fp, CircleFootprint):
            shape = b2.circleShape(radius=fp.radius)
        else:
            shape = b2.polygonShape(vertices=list(fp.points))
        self._fixture(body, shape, density=1.0)
        robot = Robot(self, name, model, body)
        self.robots[name] = robot
        for spec in model.plugins:
            plugin = make_plugin(spec)
            robot.plugins[plugin.name] = plugin
            plugin.on_initialize(self, robot)
        self._hooks_dirty = True
        return robot

    def add_plugin(self, plugin: Plugin) -> Plugin:
        """Attach a world-level plugin (e.g. moving obstacles)."""
        self.plugins.append(plugin)
        plugin.on_initialize(self, None)
        self._hooks_dirty = True
        return plugin

    # ----------------------------------------------------------------- stepping
    def _collect_hooks(self) -> None:
        from box2d_sim.plugins import Plugin

        every = list(self.plugins)
        for robot in self.robots.values():
            every.extend(robot.plugins.values())

        # Only overridden hooks are called: per-substep Python must stay tiny.
        def bound(name: str) -> list:
            return [
                getattr(p, name)
                for p in every
                if getattr(type(p), name) is not getattr(Plugin, name)
            ]

        self._before = bound("before_physics_step")
        self._after = bound("after_physics_step")
        self._end = bound("after_world_step")
        self._hooks_dirty = False

    def step(self, dt: float) -> StepReport:
        """Advance exactly `dt` seconds (a whole number of physics substeps)."""
        n_float = dt * self.physics_hz
        n = round(n_float)
        if n < 1 or abs(n_float - n) > 1e-9 * max(1.0, n_float):
            raise ValueError(
                f"dt={dt} is not a positive multiple of the physics substep {self.substep_dt}"
            )
        if self._hooks_dirty:
            self._collect_hooks()
        for robot in self.robots.values():
            for plugin in robot.plugins.values():
                plugin.readings.clear()
        h = self.substep_dt
        hz = self.physics_hz
        b2world = self._b2
        collide = b2world.contactManager.Collide
        tracker = self._tracker
        hits = self._step_hits
        hits.clear()
        before, after = self._before, self._after
        for _ in range(n):
            for hook in before:
                hook(h)
            b2world.Step(h, _VELOCITY_ITERATIONS, _POSITION_ITERATIONS)
            # Evaluate contacts at the post-step positions (Step evaluates them before
            # moving bodies); the next Step finds them already up to date.
            collide()
            self.substep_count += 1
            # Integer count / rate: no drift however many steps are taken.
            self.time = self.substep_count / hz
            for hook in after:
                hook(h)
            if tracker.active:
                self._record_hits()
        for hook in self._end:
            hook(dt)
        collisions = [Collision(r, o, p) for (r, o), p in hits.items()]
        readings = {
            name: {pname: list(p.readings) for pname, p in robot.plugins.items()}
            for name, robot in self.robots.items()
        }
        return StepReport(time=self.time, collisions=collisions, readings=readings)

    def _record_hits(self) -> None:
        hits = self._step_hits
        for robot_name, other, contact in list(self._tracker.active.values()):
            key = (robot_name, other)
            if key in hits:
                continue
            manifold = contact.worldManifold
            count = contact.manifold.pointCount
            if count > 0:
                pts = manifold.points[:count]
                px = sum(p[0] for p in pts) / count
                py = sum(p[1] for p in pts) / count
            else:  # touching without points does not happen in Box2D; be safe anyway
                px, py = self.robots[robot_name].pose[:2]
            hits[key] = (float(px), float(py))

    # ----------------------------------------------------------------- geometry
    def static_geometry(self) -> StaticGeometry:
        """Static geometry as numpy arrays, read back from Box2D (cached until changed).

        Reading the vertices back from Box2D (float32 internally) keeps the vectorised
        lidar within float32 rounding of Box2D's own ray casts.
        """
        if self._static_cache is not None:
            return self._static_cache
        polygons: List[np.ndarray] = []
        circles: List[Tuple[float, float, float]] = []
        for body in self._b2.bodies:
            if body.type != b2.staticBody:
                continue
            xf = body.transform
            for fixture in body.fixtures:
                shape = fixture.shape
                if isinstance(shape, b2.circleShape):
                    c = xf * shape.pos
                    circles.append((c[0], c[1], shape.radius))
                elif isinstance(shape, b2.polygonShape):
                    polygons.append(np.array([tuple(xf * v) for v in shape.vertices]))
        first = first_edge_indices(polygons)
        if polygons:
            starts = np.concatenate(polygons)
            # Each edge ends at the next vertex of its own polygon (the last one at the first).
            nxt = np.arange(1, starts.shape[0] + 1)
            # A polygon's last edge lies just before the next polygon's first one.
            nxt[np.append(first[1:], starts.shape[0]) - 1] = first
            ends = starts[nxt]
        else:
            starts = ends = np.zeros((0, 2))
        edges = ends - starts
        lengths = np.hypot(edges[:, 0], edges[:, 1])
        # Counter-clockwise polygons: the outward normal is the edge turned clockwise.
        normals = np.column_stack([edges[:, 1], -edges[:, 0]]) / np.maximum(lengths, 1e-12)[:, None]
        self._static_cache = StaticGeometry(
            starts=starts,
            edges=edges,
            normals=normals,
            circles=np.array(circles, dtype=np.float64).reshape(-1, 3),
            polygons=polygons,
            polygon_starts=first,
        )
        return self._static_cache

    def static_segments(self) -> np.ndarray:
        """(N, 4) x0, y0, x1, y1 of every static polygon edge."""
        return self.static_geometry().segments()

    def moving_circles(self) -> np.ndarray:
        """(K, 3) x, y, radius of the moving obstacles now."""
        if not self._moving:
            return np.zeros((0, 3))
        out = np.empty((len(self._moving), 3))
        for i, (body, radius) in enumerate(self._moving):
            pos = body.position
            out[i, 0] = pos[0]
            out[i, 1] = pos[1]
            out[i, 2] = radius
        return out

    def clearance(self, x: float, y: float, robots: bool = True) -> float:
        """Distance from (x, y) to the nearest static geometry (and robots); <= 0 inside."""
        geo = self.static_geometry()
        best = math.inf
        if geo.starts.shape[0]:
            rel = np.array([x, y]) - geo.starts
            lengths2 = np.maximum(np.einsum("ij,ij->i", geo.edges, geo.edges), 1e-18)
            s = np.clip(np.einsum("ij,ij->i", rel, geo.edges) / lengths2, 0.0, 1.0)
            d = rel - s[:, None] * geo.edges
            best = float(np.sqrt(np.einsum("ij,ij->i", d, d)).min())
            side = np.einsum("ij,ij->i", rel, geo.normals)
            # Inside a convex polygon: on the inner side of all of its edges.
            if (np.maximum.reduceat(side, geo.polygon_starts) <= 0.0).any():
                return 0.0
        if geo.circles.shape[0]:
            d = np.hypot(geo.circles[:, 0] - x, geo.circles[:, 1] - y) - geo.circles[:, 2]
            best = min(best, float(d.min()))
        if robots:
            for robot in self.robots.values():
                rx, ry, _ = robot.pose
                d = math.hypot(rx - x, ry - y) - robot.model.bounding_radius
                best = min(best, d)
        return best

    def rasterize(self, resolution: float, origin: Point, width: int, height: int) -> np.ndarray:
        """Static geometry as an occupancy grid: uint8 (height, width), 100 occupied, 0 free.

        Row 0 is the lowest y (OccupancyGrid order); cell (r, c) covers
        [origin + c * res, origin + (c + 1) * res) in x, the same in y. A cell is occupied
        when its centre lies within 0.49 cells of a shape: grids built by `add_occupancy`
        come back cell for cell, and walls thinner than a cell still leave an unbroken
        line. (cv2.fillPoly marks every cell an edge touches, which grows each shape by
        one cell on some sides.)
        """
        if not resolution > 0:
            raise ValueError("resolution must be > 0")
        width, height = int(width), int(height)
        # The scenario check and the episode's global plan raster the same static world the
        # same way at every reset: compute it once, hand out copies.
        key = (float(resolution), float(origin[0]), float(origin[1]), width, height)
        cached = self._raster_cache.get(key)
        if cached is None:
            cached = self._rasterize(resolution, origin, width, height)
            self._raster_cache[key] = cached
        return cached.copy()

    def _rasterize(self, resolution: float, origin: Point, width: int, height: int) -> np.ndarray:
        grid = np.zeros((height, width), dtype=np.uint8)
        geo = self.static_geometry()
        tol = 0.49 * resolution
        ox, oy = float(origin[0]), float(origin[1])

        def cell_window(x0: float, y0: float, x1: float, y1: float):
            # Cells whose centres may lie in the box [x0, x1] x [y0, y1] grown by tol.
            c0 = max(0, math.floor((x0 - tol - ox) / resolution - 0.5))
            c1 = min(width - 1, math.ceil((x1 + tol - ox) / resolution - 0.5))
            r0 = max(0, math.floor((y0 - tol - oy) / resolution - 0.5))
            r1 = min(height - 1, math.ceil((y1 + tol - oy) / resolution - 0.5))
            if c0 > c1 or r0 > r1:
                return None
            xs = ox + (np.arange(c0, c1 + 1) + 0.5) * resolution
            ys = oy + (np.arange(r0, r1 + 1) + 0.5) * resolution
            return (slice(r0, r1 + 1), slice(c0, c1 + 1)), xs[None, :], ys[:, None]

        start = 0
        for poly in geo.polygons:
            k = poly.shape[0]
            normals = geo.normals[start : start + k]
            start += k
            lo, hi = poly.min(axis=0), poly.max(axis=0)
            window = cell_window(lo[0], lo[1], hi[0], hi[1])
            if window is None:
                continue
            index, xs, ys = window
            # Inside all edges' half-planes: the edge tests stacked along a first axis.
            vx, vy = poly[:, 0, None, None], poly[:, 1, None, None]
            nx, ny = normals[:, 0, None, None], normals[:, 1, None, None]
            inside = (nx * (xs - vx) + ny * (ys - vy) <= tol).all(axis=0)
            grid[index][inside] = 100
        for cx, cy, r in geo.circles:
            window = cell_window(cx - r, cy - r, cx + r, cy + r)
            if window is None:
                continue
            index, xs, ys = window
            inside = (xs - cx) ** 2 + (ys - cy) ** 2 <= (r + tol) ** 2
            grid[index][inside] = 100
        return grid


def _convex_ccw(points: Sequence[Point], where: str) -> Tuple[Tuple[float, float], ...]:
    """Validate a convex polygon and return it counter-clockwise."""
    try:
        pts = [(float(p[0]), float(p[1])) for p in points]
    except (TypeError, ValueError, IndexError):
        raise ConfigError(f"{where}: expected a list of [x, y] points") from None
    check(
        3 <= len(pts) <= _MAX_POLYGON_VERTICES,
        where,
        f"needs 3 to {_MAX_POLYGON_VERTICES} points, got {len(pts)}",
    )
    check(all(math.isfinite(c) for p in pts for c in p), where, "points must be finite")
    area = 0.0
    for (x0, y0), (x1, y1) in zip(pts, pts[1:] + pts[:1]):
        area += x0 * y1 - x1 * y0
    check(abs(area) > 1e-9, where, "polygon has no area")
    if area < 0:
        pts.reverse()
    n = len(pts)
    for i in range(n):
        (x0, y0), (x1, y1), (x2, y2) = pts[i], pts[(i + 1) % n], pts[(i + 2) % n]
        cross = (x1 - x0) * (y2 - y1) - (y1 - y0) * (x2 - x1)
        check(cross > 1e-12, where, "polygon must be convex (split non-convex shapes)")
    return tuple(pts)


def _merge_rectangles(grid: np.ndarray) -> List[Tuple[int, int, int, int]]:
    """Cover the True cells with rectangles (col0, row0, cols, rows): row runs merged up."""
    rects: List[Tuple[int, int, int, int]] = []
    open_runs: Dict[Tuple[int, int], int] = {}  # (col0, col1) -> first row
    rows = grid.shape[0]
    for r in range(rows + 1):
        runs = set()
        if r < rows:
            padded = np.concatenate([[False], grid[r], [False]]).astype(np.int8)
            change = np.flatnonzero(np.diff(padded))
            runs = {(int(a), int(b)) for a, b in zip(change[0::2], change[1::2])}
        for run in list(open_runs):
            if run not in runs:
                start = open_runs.pop(run)
                rects.append((run[0], start, run[1] - run[0], r - start))
        for run in runs:
            open_runs.setdefault(run, r)
    rects.sort(key=lambda t: (t[1], t[0]))
    return rects
