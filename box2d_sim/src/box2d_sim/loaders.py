"""YAML loaders for robot models and flatland-like world files.

Everything read goes through typed dataclasses (config.load_dataclass), so an unknown
key, a missing file or a wrong type fails at load time with the file and key named.
Relative paths resolve against the file that names them, as flatland and map_server do.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Tuple, Union

import cv2
import numpy as np
import yaml

from box2d_sim.config import check, load_dataclass
from box2d_sim.errors import ConfigError, SimError
from box2d_sim.plugins import MovingObstacles, MovingObstaclesConfig, plugin_spec_from_dict
from box2d_sim.world import CircleFootprint, PolygonFootprint, Robot, RobotModel, World

__all__ = [
    "OccupancyMap",
    "RobotEntry",
    "WorldSpec",
    "load_map",
    "load_model",
    "load_world",
    "read_yaml",
]

PathLike = Union[str, "os.PathLike[str]"]


def read_yaml(path: PathLike) -> Dict[str, Any]:
    """Read a YAML mapping; every failure is a ConfigError naming the file."""
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as handle:
            data = yaml.safe_load(handle)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(f"{path}: malformed YAML{where}: {problem}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return data


def _resolve(base_file: str, relative: str) -> str:
    if os.path.isabs(relative):
        return relative
    return os.path.join(os.path.dirname(base_file), relative)


# ----------------------------------------------------------------------- robot models
@dataclass
class _CircleFootprintSpec:
    radius: float

    def __post_init__(self) -> None:
        check(self.radius > 0, "radius", "must be > 0")


@dataclass
class _PolygonFootprintSpec:
    points: List[Tuple[float, float]]


@dataclass
class _ModelFile:
    footprint: Dict[str, Any]
    plugins: List[Dict[str, Any]] = field(default_factory=list)


def load_model(source: Union[PathLike, Dict[str, Any]], where: Optional[str] = None) -> RobotModel:
    """Build a RobotModel from a model YAML file or an already-parsed dict."""
    if isinstance(source, dict):
        data, where = source, where or "<model>"
    else:
        where = where or os.fspath(source)
        data = read_yaml(source)
    raw = load_dataclass(_ModelFile, data, where)
    fp = dict(raw.footprint)
    fp_type = fp.pop("type", None)
    if fp_type == "circle":
        spec = load_dataclass(_CircleFootprintSpec, fp, f"{where}.footprint")
        footprint: Union[CircleFootprint, PolygonFootprint] = CircleFootprint(spec.radius)
    elif fp_type == "polygon":
        pspec = load_dataclass(_PolygonFootprintSpec, fp, f"{where}.footprint")
        try:
            footprint = PolygonFootprint(tuple(pspec.points))
        except ConfigError as exc:
            raise ConfigError(f"{where}.footprint.{exc}") from None
    else:
        raise ConfigError(
            f"{where}.footprint.type: expected 'circle' or 'polygon', got {fp_type!r}"
        )
    plugins = [
        plugin_spec_from_dict(entry, f"{where}.plugins[{i}]") for i, entry in enumerate(raw.plugins)
    ]
    names = [p.name for p in plugins]
    dup = sorted({n for n in names if names.count(n) > 1})
    check(not dup, f"{where}.plugins", f"duplicate plugin name {dup[0] if dup else ''!r}")
    return RobotModel(footprint=footprint, plugins=plugins, source=where)


# ----------------------------------------------------------------------- maps
@dataclass
class _MapFile:
    """map_server's map YAML."""

    image: str
    resolution: float
    origin: Tuple[float, float, float]
    negate: Union[bool, int] = 0
    occupied_thresh: float = 0.65
    free_thresh: float = 0.196
    mode: str = "trinary"

    def __post_init__(self) -> None:
        check(self.resolution > 0 and math.isfinite(self.resolution), "resolution", "must be > 0")
        check(0.0 <= self.occupied_thresh <= 1.0, "occupied_thresh", "must be in [0, 1]")
        check(0.0 <= self.free_thresh <= 1.0, "free_thresh", "must be in [0, 1]")
        check(all(math.isfinite(v) for v in self.origin), "origin", "must be finite")
        # Box2D boxes are axis-aligned here; rotated maps are rare and not supported.
        check(self.origin[2] == 0.0, "origin", "a rotated map origin (yaw != 0) is not supported")


@dataclass
class OccupancyMap:
    grid: np.ndarray  # bool (rows, cols), row 0 = lowest y
    resolution: float
    origin: Tuple[float, float]

    @property
    def bounds(self) -> Tuple[float, float, float, float]:
        rows, cols = self.grid.shape
        x0, y0 = self.origin
        return (x0, y0, x0 + cols * self.resolution, y0 + rows * self.resolution)


def load_map(path: PathLike) -> OccupancyMap:
    """Read a map_server map (YAML + PNG/PGM) into an occupied-cell grid."""
    path = os.fspath(path)
    spec = load_dataclass(_MapFile, read_yaml(path), path)
    image_path = _resolve(path, spec.image)
    if not os.path.isfile(image_path):
        raise ConfigError(f"{path}.image: file not found: {spec.image}")
    pixels = cv2.imread(image_path, cv2.IMREAD_GRAYSCALE)
    if pixels is None:
        raise ConfigError(f"{path}.image: cannot decode image {spec.image}")
    p = pixels.astype(np.float64) / 255.0
    occupancy = p if spec.negate else 1.0 - p
    # Images store the top row first; the map's row 0 is its lowest y.
    grid = np.flipud(occupancy > spec.occupied_thresh)
    return OccupancyMap(np.ascontiguousarray(grid), spec.resolution, spec.origin[:2])


# ----------------------------------------------------------------------- worlds
@dataclass
class _Box:
    center: Tuple[float, float]
    size: Tuple[float, float]
    angle: float = 0.0
    name: Optional[str] = None


@dataclass
class _Circle:
    center: Tuple[float, float]
    radius: float
    name: Optional[str] = None

    def __post_init__(self) -> None:
        check(self.radius > 0, "radius", "must be > 0")


@dataclass
class _Polygon:
    points: List[Tuple[float, float]]
    name: Optional[str] = None


@dataclass
class _Wall:
    start: Tuple[float, float]
    end: Tuple[float, float]
    thickness: float = 0.05
    name: Optional[str] = None

    def __post_init__(self) -> None:
        check(self.thickness > 0, "thickness", "must be > 0")


_OBSTACLE_TYPES = {"box": _Box, "circle": _Circle, "polygon": _Polygon, "wall": _Wall}


@dataclass
class _RobotEntryFile:
    name: str
    model: Union[str, Dict[str, Any]]
    pose: Tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass
class _WorldFile:
    obstacles: List[Dict[str, Any]] = field(default_factory=list)
    map: Optional[str] = None
    robots: List[Dict[str, Any]] = field(default_factory=list)
    moving_obstacles: Optional[Dict[str, Any]] = None
    bounds: Optional[Tuple[float, float, float, float]] = None
    physics_hz: float = 50.0

    def __post_init__(self) -> None:
        check(self.physics_hz > 0, "physics_hz", "must be > 0")


@dataclass
class RobotEntry:
    name: str
    model: RobotModel
    pose: Tuple[float, float, float]


@dataclass
class WorldSpec:
    """A loaded world file, ready to build any number of seeded worlds."""

    source: str
    obstacles: List[Tuple[str, Any]]  # (type, validated spec) in file order
    occupancy: Optional[OccupancyMap]
    robots: List[RobotEntry]
    moving_obstacles: Optional[MovingObstaclesConfig]
    bounds: Optional[Tuple[float, float, float, float]]
    physics_hz: float = 50.0

    def build(self, seed: int = 0) -> Tuple[World, Dict[str, Robot]]:
        """A fresh World: static geometry, then robots, then people (spawned clear of both)."""
        world = World(seed=seed, physics_hz=self.physics_hz)
        world.bounds = self.bounds
        try:
            for i, (kind, spec) in enumerate(self.obstacles):
                name = spec.name or f"{kind}_{i}"
                if kind == "box":
                    world.add_box(name, spec.center, spec.size, spec.angle)
                elif kind == "circle":
                    world.add_circle(name, spec.center, spec.radius)
                elif kind == "polygon":
                    world.add_polygon(name, spec.points)
                else:
                    world.add_wall(name, spec.start, spec.end, spec.thickness)
            if self.occupancy is not None:
                occ = self.occupancy
                world.add_occupancy(occ.grid, occ.resolution, occ.origin)
            robots = {r.name: world.add_robot(r.name, r.model, r.pose) for r in self.robots}
            if self.moving_obstacles is not None:
                world.add_plugin(MovingObstacles("moving_obstacles", self.moving_obstacles))
        except SimError as exc:
            raise type(exc)(f"{self.source}: {exc}") from None
        return world, robots


def load_world(path: PathLike) -> WorldSpec:
    """Load a world YAML (obstacles, optional map, robots, moving obstacles, bounds)."""
    path = os.fspath(path)
    raw = load_dataclass(_WorldFile, read_yaml(path), path)
    obstacles: List[Tuple[str, Any]] = []
    for i, entry in enumerate(raw.obstacles):
        where = f"{path}.obstacles[{i}]"
        if not isinstance(entry, dict):
            raise ConfigError(f"{where}: expected a mapping")
        entry = dict(entry)
        kind = entry.pop("type", None)
        if kind not in _OBSTACLE_TYPES:
            known = ", ".join(sorted(_OBSTACLE_TYPES))
            raise ConfigError(f"{where}.type: unknown obstacle type {kind!r} (known: {known})")
        obstacles.append((kind, load_dataclass(_OBSTACLE_TYPES[kind], entry, where)))
    occupancy = load_map(_resolve(path, raw.map)) if raw.map is not None else None
    robots = []
    models: Dict[str, RobotModel] = {}
    for i, entry in enumerate(raw.robots):
        where = f"{path}.robots[{i}]"
        spec = load_dataclass(_RobotEntryFile, entry, where)
        if isinstance(spec.model, dict):
            model = load_model(spec.model, f"{where}.model")
        else:
            model_path = _resolve(path, spec.model)
            if not os.path.isfile(model_path):
                raise ConfigError(f"{where}.model: file not found: {spec.model}")
            if model_path not in models:
                models[model_path] = load_model(model_path)
            model = models[model_path]
        robots.append(RobotEntry(spec.name, model, spec.pose))
    names = [r.name for r in robots]
    check(len(set(names)) == len(names), f"{path}.robots", "robot names must be unique")
    bounds = raw.bounds
    if bounds is None and occupancy is not None:
        bounds = occupancy.bounds
    moving = None
    if raw.moving_obstacles is not None:
        moving = load_dataclass(
            MovingObstaclesConfig, raw.moving_obstacles, f"{path}.moving_obstacles"
        )
        if moving.count > 0 and moving.bounds is None and bounds is None:
            raise ConfigError(
                f"{path}.moving_obstacles.bounds: required when the world has no bounds or map"
            )
    return WorldSpec(
        source=path,
        obstacles=obstacles,
        occupancy=occupancy,
        robots=robots,
        moving_obstacles=moving,
        bounds=bounds,
        physics_hz=raw.physics_hz,
    )
