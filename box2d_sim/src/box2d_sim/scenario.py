"""Seeded random scenarios with curriculum knobs (world family, obstacle count, start-goal
distance, people).

Families (`ScenarioConfig.family`, one of FAMILIES): `clutter` (the default) lays out
`num_static` random boxes and circles; `posts`, `office`, `warehouse` and `traps` are
layouts with their own knobs (`box2d_sim.families`). People (`num_moving`) walk in any of
them. A seed gives the same world in every run, and `clutter` gives the worlds it gave
before the other families existed.

A scenario is only returned when its start and goal are joined by a path the robot's
footprint fits through: the static world is rasterised, dilated by the footprint radius
(configuration space), and start and goal must lie in the same free 4-connected
component. Moving obstacles are ignored for that check; they do not stay anywhere.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import cv2
import numpy as np

from box2d_sim.errors import ScenarioError
from box2d_sim.families import (
    Layout,
    OfficeConfig,
    PostsConfig,
    TrapsConfig,
    WarehouseConfig,
    lay_out_office,
    lay_out_posts,
    lay_out_traps,
    lay_out_warehouse,
)
from box2d_sim.plugins import MovingObstacles, MovingObstaclesConfig
from box2d_sim.world import RobotModel, World

__all__ = [
    "FAMILIES",
    "MAX_ARENA_SIZE",
    "MAX_MOVING",
    "MAX_STATIC",
    "OfficeConfig",
    "PostsConfig",
    "Scenario",
    "ScenarioConfig",
    "TrapsConfig",
    "WarehouseConfig",
    "generate_scenario",
    "sample_start_goal",
]

FAMILIES = ("clutter", "posts", "office", "warehouse", "traps")
"""World families of the generator; `clutter` is the default and today's worlds."""

_WALL_THICKNESS = 0.1
# Extra clearance around the footprint for start and goal cells (raster rounding).
_CLEARANCE_MARGIN = 0.05
# Start cells tried per obstacle layout before drawing a new layout.
_STARTS_PER_LAYOUT = 5

# Limits that keep one request cheap (a ~reset with 2**31 obstacles or a 1e300 m arena would
# hold the simulator for ever). Failing at the limits costs a few seconds at most.
MAX_ARENA_SIZE = 50.0
"""Largest arena side [m]: the path check rasterises it (1000 x 1000 cells at 0.05 m)."""
MAX_STATIC = 1000
"""Most static obstacles (clutter): a Box2D world of 11,000 took 0.57 s per step."""
MAX_MOVING = 100
"""Most people."""
MAX_STATIC_COVER = 1.0
"""Static obstacles' expected footprint (disc estimate) per arena area: more cannot be laid
out with a free path (measured: 100 in a 5 m arena failed after 5.6 s, 5000 in a 10 m one
after 41 s)."""
MAX_MOVING_COVER = 0.25
"""People's footprint per arena area."""
MAX_MOVING_FAILURES = 5
"""Layouts on which the people did not fit before giving up (a denser crowd than the free
space takes fails on every layout: 100 people in a 5 m arena took 18 s over 200 layouts)."""


@dataclass
class ScenarioConfig:
    """Curriculum knobs; distances in metres."""

    arena_size: float = 10.0  # square arena side
    num_static: int = 20  # random boxes and circles
    num_moving: int = 5  # people
    min_goal_distance: float = 1.0  # straight-line start-goal distance
    max_goal_distance: float = 8.0
    static_size: Tuple[float, float] = (0.2, 0.8)  # side / diameter range
    wall: bool = True  # boundary walls around the arena
    max_attempts: int = 200  # obstacle layouts tried before giving up
    moving_radius: float = 0.25
    moving_speed: Tuple[float, float] = (0.3, 1.0)
    grid_resolution: float = 0.05  # raster used for the path check
    physics_hz: float = 50.0
    family: str = "clutter"
    """One of FAMILIES. `clutter`: num_static boxes and circles of static_size; the other
    families lay out their own obstacles from their knobs below (num_static and
    static_size unused)."""
    posts: PostsConfig = field(default_factory=PostsConfig)
    office: OfficeConfig = field(default_factory=OfficeConfig)
    warehouse: WarehouseConfig = field(default_factory=WarehouseConfig)
    traps: TrapsConfig = field(default_factory=TrapsConfig)


@dataclass
class Scenario:
    world: World
    robot: str  # name of the robot in `world.robots`
    start: Tuple[float, float, float]
    goal: Tuple[float, float]
    world_id: str
    features: Dict[str, List[Tuple[float, ...]]] = field(default_factory=dict)
    """What a family's layout placed (doors, aisles, traps, ...; see families.Layout);
    empty for clutter."""


def _validate(cfg: ScenarioConfig, model: RobotModel) -> None:
    def fail(message: str) -> None:
        raise ScenarioError(message)

    if not (cfg.arena_size > 0 and math.isfinite(cfg.arena_size)):
        fail(f"arena_size must be > 0, got {cfg.arena_size}")
    if cfg.arena_size > MAX_ARENA_SIZE:
        fail(f"arena_size {cfg.arena_size:g} m is above the limit of {MAX_ARENA_SIZE:g} m")
    if cfg.num_static < 0:
        fail(f"num_static must be >= 0, got {cfg.num_static}")
    if cfg.num_moving < 0:
        fail(f"num_moving must be >= 0, got {cfg.num_moving}")
    if cfg.num_static > MAX_STATIC:
        fail(f"num_static {cfg.num_static} is above the limit of {MAX_STATIC}")
    if cfg.num_moving > MAX_MOVING:
        fail(f"num_moving {cfg.num_moving} is above the limit of {MAX_MOVING}")
    area = cfg.arena_size**2
    people = cfg.num_moving * math.pi * cfg.moving_radius**2
    if people > MAX_MOVING_COVER * area:
        most = int(MAX_MOVING_COVER * area / (math.pi * cfg.moving_radius**2))
        fail(
            f"{cfg.num_moving} people of radius {cfg.moving_radius:g} m do not fit a "
            f"{cfg.arena_size:g} m arena (at most {most})"
        )
    if cfg.min_goal_distance < 0:
        fail(f"min_goal_distance must be >= 0, got {cfg.min_goal_distance}")
    if cfg.min_goal_distance > cfg.max_goal_distance:
        fail(
            f"min_goal_distance {cfg.min_goal_distance} > max_goal_distance {cfg.max_goal_distance}"
        )
    lo, hi = cfg.static_size
    if not 0 < lo <= hi:
        fail(f"static_size needs 0 < min <= max, got {cfg.static_size}")
    if hi >= cfg.arena_size:
        fail(f"static_size {hi} does not fit a {cfg.arena_size} m arena")
    if cfg.max_attempts < 1:
        fail(f"max_attempts must be >= 1, got {cfg.max_attempts}")
    if not 0 < cfg.grid_resolution <= 0.5 * model.bounding_radius:
        fail(f"grid_resolution {cfg.grid_resolution} must be in (0, robot radius / 2]")
    inner = cfg.arena_size - 2.0 * (model.bounding_radius + _CLEARANCE_MARGIN)
    if cfg.wall:
        inner -= _WALL_THICKNESS
    if inner <= 0:
        fail(
            f"a {cfg.arena_size} m arena leaves no room for a robot of radius "
            f"{model.bounding_radius}"
        )
    if cfg.min_goal_distance > inner * math.sqrt(2.0):
        fail(
            f"a {cfg.arena_size} m arena is too small for min_goal_distance "
            f"{cfg.min_goal_distance} (at most {inner * math.sqrt(2.0):.2f} m fits)"
        )
    if cfg.family == "clutter":
        # E[s^2] of a size drawn uniformly in [lo, hi], as discs of that diameter.
        each = math.pi / 4.0 * (lo * lo + lo * hi + hi * hi) / 3.0
        if cfg.num_static * each > MAX_STATIC_COVER * area:
            most = int(MAX_STATIC_COVER * area / each)
            fail(
                f"{cfg.num_static} static obstacles of size {lo:g}-{hi:g} m do not fit a "
                f"{cfg.arena_size:g} m arena with a free path (at most {most})"
            )
    if cfg.family not in FAMILIES:
        fail(f"family must be one of {', '.join(FAMILIES)}, got {cfg.family!r}")
    if cfg.family != "clutter":
        _validate_family(cfg, model, fail)


def _validate_family(cfg: ScenarioConfig, model: RobotModel, fail) -> None:
    knobs = getattr(cfg, cfg.family)
    for knob in dataclasses.fields(knobs):
        value = getattr(knobs, knob.name)
        name = f"{cfg.family}.{knob.name}"
        if isinstance(value, tuple):
            lo, hi = value
            least = 0 if isinstance(lo, int) else 1e-9
            if not least <= lo <= hi:
                fail(f"{name} needs {'0 <=' if least == 0 else '0 <'} min <= max, got {value}")
        elif knob.name.endswith("_prob"):
            if not 0.0 <= value <= 1.0:
                fail(f"{name} must be in [0, 1], got {value}")
        elif not value >= 0.0:
            fail(f"{name} must be >= 0, got {value}")
    a = cfg.arena_size
    if cfg.family == "office":
        oc = cfg.office
        need = max(
            2.0 * oc.min_room_depth + oc.corridor_width[1],
            2.0 * oc.room_width[0] + oc.corridor_width[1] if oc.cross_corridor_prob > 0 else 0.0,
        )
        if a < need:
            fail(f"office: a {a:g} m arena is too small for its rooms and corridors ({need:g} m)")
    elif cfg.family == "warehouse":
        wc = cfg.warehouse
        need = wc.end_aisle[1] + wc.rack_depth[1] + wc.end_aisle[0]
        if a < need:
            fail(f"warehouse: a {a:g} m arena is too small for a row of racks ({need:g} m)")
    elif cfg.family == "traps":
        tc = cfg.traps
        room = 2.0 * (model.bounding_radius + tc.clearance) + tc.wall_thickness
        if cfg.max_goal_distance <= room:
            fail(
                f"traps: max_goal_distance {cfg.max_goal_distance:g} leaves no room for a trap "
                f"between start and goal (needs > {room:g} m)"
            )


def _world_id(cfg: ScenarioConfig, seed: int) -> str:
    if cfg.family != "clutter":
        return (
            f"scenario_seed{seed}_{cfg.family}_arena{cfg.arena_size:g}_moving{cfg.num_moving}"
            f"_goal{cfg.min_goal_distance:g}-{cfg.max_goal_distance:g}"
        )
    return (
        f"scenario_seed{seed}_arena{cfg.arena_size:g}_static{cfg.num_static}"
        f"_moving{cfg.num_moving}_goal{cfg.min_goal_distance:g}-{cfg.max_goal_distance:g}"
    )


def _arena(cfg: ScenarioConfig, world_seed: int) -> World:
    world = World(seed=world_seed, physics_hz=cfg.physics_hz)
    a = cfg.arena_size
    world.bounds = (0.0, 0.0, a, a)
    if cfg.wall:
        half = 0.5 * _WALL_THICKNESS
        # Walls sit just outside the arena so the whole [0, a]^2 square stays usable.
        corners = [(-half, -half), (a + half, -half), (a + half, a + half), (-half, a + half)]
        for i in range(4):
            world.add_wall(f"wall_{i}", corners[i], corners[(i + 1) % 4], _WALL_THICKNESS)
    return world


def _build_family(
    cfg: ScenarioConfig, model: RobotModel, gen: np.random.Generator, world_seed: int
) -> Tuple[World, Layout]:
    world = _arena(cfg, world_seed)
    a, r = cfg.arena_size, model.bounding_radius
    if cfg.family == "posts":
        layout = lay_out_posts(world, a, r, cfg.posts, gen)
    elif cfg.family == "office":
        layout = lay_out_office(world, a, cfg.office, gen)
    elif cfg.family == "warehouse":
        layout = lay_out_warehouse(world, a, cfg.warehouse, gen)
    else:
        goals = (cfg.min_goal_distance, cfg.max_goal_distance)
        layout = lay_out_traps(world, a, r, goals, cfg.traps, gen)
    return world, layout


def _build_static(cfg: ScenarioConfig, gen: np.random.Generator, world_seed: int) -> World:
    world = _arena(cfg, world_seed)
    a = cfg.arena_size
    lo, hi = cfg.static_size
    for i in range(cfg.num_static):
        if gen.random() < 0.5:
            w, h = gen.uniform(lo, hi, 2)
            reach = 0.5 * math.hypot(w, h)
            cx, cy = gen.uniform(reach, a - reach, 2) if a > 2 * reach else (0.5 * a, 0.5 * a)
            world.add_box(f"box_{i}", (cx, cy), (w, h), float(gen.uniform(-math.pi, math.pi)))
        else:
            r = 0.5 * gen.uniform(lo, hi)
            cx, cy = gen.uniform(r, a - r, 2)
            world.add_circle(f"circle_{i}", (cx, cy), r)
    return world


def _free_space(
    world: World, bounds: Tuple[float, float, float, float], res: float, radius: float
) -> np.ndarray:
    """Configuration-space free mask over `bounds` as connected-component labels (0 = blocked)."""
    xmin, ymin, xmax, ymax = bounds
    cols = math.ceil((xmax - xmin) / res)
    rows = math.ceil((ymax - ymin) / res)
    occupied = world.rasterize(res, (xmin, ymin), cols, rows)
    k = math.ceil((radius + _CLEARANCE_MARGIN) / res)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1))
    # Outside the bounds counts as occupied even without walls: the robot must stay in.
    padded = cv2.copyMakeBorder(occupied, k, k, k, k, cv2.BORDER_CONSTANT, value=100)
    blocked = cv2.dilate(padded, kernel)[k:-k, k:-k]
    free = (blocked == 0).astype(np.uint8)
    _, labels = cv2.connectedComponents(free, connectivity=4)
    return labels


def _pick_start_goal(
    labels: np.ndarray,
    origin: Tuple[float, float],
    res: float,
    min_distance: float,
    max_distance: float,
    gen: np.random.Generator,
) -> Optional[Tuple[Tuple[float, float], Tuple[float, float]]]:
    height, width = labels.shape
    # Free cells in row-major order; start and goal are drawn by their rank in it.
    free = np.flatnonzero(labels)
    if free.size == 0:
        return None
    # Tests run on the whole grid (cell centres by column and by row, broadcast) rather than
    # on gathered per-free-cell arrays: the k-th candidate is the same cell either way.
    col_x = origin[0] + (np.arange(width) + 0.5) * res
    row_y = origin[1] + (np.arange(height) + 0.5) * res
    for _ in range(_STARTS_PER_LAYOUT):
        row, col = divmod(int(free[int(gen.integers(free.size))]), width)
        x, y = col_x[col], row_y[row]
        d = np.hypot((col_x - x)[None, :], (row_y - y)[:, None])
        same = labels == labels[row, col]
        ok = np.flatnonzero(same & (d >= min_distance) & (d <= max_distance))
        if ok.size:
            goal_row, goal_col = divmod(int(ok[gen.integers(ok.size)]), width)
            return (float(x), float(y)), (float(col_x[goal_col]), float(row_y[goal_row]))
    return None


def _check_pair(
    labels: np.ndarray,
    res: float,
    pair: Tuple[Tuple[float, float], Tuple[float, float]],
    min_distance: float,
    max_distance: float,
) -> Optional[Tuple[Tuple[float, float], Tuple[float, float]]]:
    """A layout's own start and goal, moved to their cells' centres (as picked ones are),
    if both lie in one free component and still `min/max_distance` apart."""
    height, width = labels.shape
    cells = []
    for x, y in pair:
        col, row = math.floor(x / res), math.floor(y / res)
        if not (0 <= col < width and 0 <= row < height) or labels[row, col] == 0:
            return None
        cells.append((row, col))
    (r0, c0), (r1, c1) = cells
    if labels[r0, c0] != labels[r1, c1]:
        return None
    start = ((c0 + 0.5) * res, (r0 + 0.5) * res)
    goal = ((c1 + 0.5) * res, (r1 + 0.5) * res)
    if not min_distance <= math.hypot(goal[0] - start[0], goal[1] - start[1]) <= max_distance:
        return None
    return start, goal


def sample_start_goal(
    world: World,
    model: RobotModel,
    cfg: ScenarioConfig,
    gen: np.random.Generator,
    bounds: Optional[Tuple[float, float, float, float]] = None,
) -> Tuple[Tuple[float, float, float], Tuple[float, float]]:
    """A start pose and goal in an existing world (e.g. loaded from a world file), joined by
    a collision-free path for the footprint and `cfg.min/max_goal_distance` apart."""
    bounds = bounds or world.bounds
    if bounds is None:
        raise ScenarioError("the world has no bounds to sample a start and goal in")
    res = cfg.grid_resolution
    labels = _free_space(world, bounds, res, model.bounding_radius)
    pair = _pick_start_goal(
        labels, bounds[:2], res, cfg.min_goal_distance, cfg.max_goal_distance, gen
    )
    if pair is None:
        raise ScenarioError(
            f"no start and goal {cfg.min_goal_distance:g}-{cfg.max_goal_distance:g} m apart "
            f"with a free path for a {model.bounding_radius:g} m robot in this world"
        )
    (sx, sy), goal = pair
    return (sx, sy, float(gen.uniform(-math.pi, math.pi))), goal


def generate_scenario(
    cfg: ScenarioConfig, model: RobotModel, seed: int, robot_name: str = "robot"
) -> Scenario:
    """A world with random obstacles, the robot at a start pose, and a reachable goal."""
    _validate(cfg, model)
    # One stream lays out the scenario, another seeds the world (noise, people), so
    # changing the number of layout draws never shifts the sensor noise.
    layout_seq, world_seq = np.random.SeedSequence(seed).spawn(2)
    gen = np.random.default_rng(layout_seq)
    world_seed = int(world_seq.generate_state(1)[0])
    people_failures = 0
    for _ in range(cfg.max_attempts):
        layout = None
        if cfg.family == "clutter":
            world = _build_static(cfg, gen, world_seed)
        else:
            world, layout = _build_family(cfg, model, gen, world_seed)
        arena = (0.0, 0.0, cfg.arena_size, cfg.arena_size)
        labels = _free_space(world, arena, cfg.grid_resolution, model.bounding_radius)
        if layout is not None and layout.pair is not None:
            pair = _check_pair(
                labels,
                cfg.grid_resolution,
                layout.pair,
                cfg.min_goal_distance,
                cfg.max_goal_distance,
            )
        else:
            pair = _pick_start_goal(
                labels,
                (0.0, 0.0),
                cfg.grid_resolution,
                cfg.min_goal_distance,
                cfg.max_goal_distance,
                gen,
            )
        if pair is None:
            continue
        (sx, sy), goal = pair
        start = (sx, sy, float(gen.uniform(-math.pi, math.pi)))
        world.add_robot(robot_name, model, start)
        if cfg.num_moving:
            people = MovingObstaclesConfig(
                count=cfg.num_moving,
                radius=cfg.moving_radius,
                speed=cfg.moving_speed,
                bounds=(0.0, 0.0, cfg.arena_size, cfg.arena_size),
            )
            try:
                world.add_plugin(MovingObstacles("moving_obstacles", people))
            except ScenarioError as err:
                people_failures += 1
                if people_failures >= MAX_MOVING_FAILURES:
                    raise ScenarioError(
                        f"cannot place {cfg.num_moving} people of radius {cfg.moving_radius:g} "
                        f"m in the free space of a {cfg.arena_size:g} m arena on "
                        f"{people_failures} layouts ({err})"
                    ) from None
                continue
        features = {} if layout is None else layout.features
        return Scenario(world, robot_name, start, goal, _world_id(cfg, seed), features)
    if cfg.family != "clutter":
        raise ScenarioError(
            f"cannot lay out a {cfg.family} world in a {cfg.arena_size:g} m arena with a "
            f"reachable start and goal {cfg.min_goal_distance:g}-{cfg.max_goal_distance:g} m "
            f"apart after {cfg.max_attempts} attempts"
        )
    lo, hi = cfg.static_size
    raise ScenarioError(
        f"cannot place {cfg.num_static} static obstacles of size {lo:g}-{hi:g} m in a "
        f"{cfg.arena_size:g} m arena with a reachable start and goal "
        f"{cfg.min_goal_distance:g}-{cfg.max_goal_distance:g} m apart "
        f"after {cfg.max_attempts} attempts"
    )
