"""Rolling-window local costmap that speaks costmap_2d's values (pure numpy + OpenCV).

Two layers, as in a costmap_2d ``local_costmap`` with ``obstacle_layer`` + ``inflation_layer``:

* the obstacle layer keeps a persistent grid of LETHAL / FREE (/ NO_INFORMATION when
  ``track_unknown_space``) cells, ray-traced clear and marked from laser scans;
* the inflation layer turns it into the master grid ``costs`` with costmap_2d's formula.

Typical cycle (one per control period)::

    cm.update_origin(robot_x, robot_y)
    for scan, pose in scans:            # several sensors fuse into one grid
        cm.mark_and_clear(scan, pose)
    costs = cm.compute_costs()

Deliberate choices (all documented where they are made):

* Distances for inflation are exact Euclidean distances between cell centres
  (``cv2.distanceTransform`` with ``DIST_L2`` and ``DIST_MASK_PRECISE``, which is an exact
  EDT), exactly what costmap_2d's ``distanceLookup`` caches. Radius comparisons carry a
  1e-9 m tolerance so that a cell at exactly ``inscribed_radius`` does not flip with floating
  point rounding (3 cells of 0.1 m are 0.30000000000000004 m, which costmap_2d's plain ``<=``
  would put outside an inscribed radius of 0.3 m).
* Like costmap_2d's inflation layer (``inflate_unknown`` false), an unknown cell is only
  overwritten by inflation when the inflated cost is at least INSCRIBED.
* Within one cycle (between two ``compute_costs`` calls) a cell marked by any scan is not
  cleared by another scan: this is costmap_2d's order (clear all observations, then mark
  all), so fusing several sensors does not depend on the order of the calls.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import cv2
import numpy as np

from box2d_sim.config import load_dataclass

__all__ = [
    "FREE_SPACE",
    "INSCRIBED",
    "LETHAL",
    "NO_INFORMATION",
    "CostmapConfig",
    "CostmapError",
    "LocalCostmap",
    "ScanInput",
    "cost_to_occupancy",
    "grid_update_region",
    "inflation_cost",
    "occupancy_to_cost",
]

# Metres a hit point is moved along its beam before it is binned (see mark_and_clear).
_EDGE_NUDGE = 1e-6

FREE_SPACE = 0
INSCRIBED = 253
LETHAL = 254
NO_INFORMATION = 255

# Radius comparisons tolerate this much (metres) so that exact-boundary cells do not depend on
# how resolution * cells happens to round.
_RADIUS_EPS = 1e-9


class CostmapError(ValueError):
    """Bad costmap configuration or input; the message names the offending field or value."""


# --------------------------------------------------------------------------------------------
# Value table (costmap_2d Costmap2DPublisher and its inverse)
# --------------------------------------------------------------------------------------------


def _build_cost_to_occupancy() -> np.ndarray:
    table = np.zeros(256, dtype=np.int8)
    c = np.arange(1, 253)
    table[1:253] = 1 + (97 * (c - 1)) // 251
    table[INSCRIBED] = 99
    table[LETHAL] = 100
    table[NO_INFORMATION] = -1
    return table


def _build_occupancy_to_cost(forward: np.ndarray) -> np.ndarray:
    # Indexed by value + 1, so -1..100 -> 0..101.
    table = np.zeros(102, dtype=np.uint8)
    table[0] = NO_INFORMATION
    table[1] = FREE_SPACE
    table[100] = INSCRIBED
    table[101] = LETHAL
    # Walk costs downwards so that the smallest cost giving each value is what remains.
    for c in range(252, 0, -1):
        table[int(forward[c]) + 1] = c
    return table


_COST_TO_OCC = _build_cost_to_occupancy()
_COST_TO_OCC_U8 = _COST_TO_OCC.view(np.uint8)
_OCC_TO_COST = _build_occupancy_to_cost(_COST_TO_OCC)


def cost_to_occupancy(costs: np.ndarray) -> np.ndarray:
    """Internal costs (uint8) -> published OccupancyGrid values (int8), costmap_2d's table.

    0 -> 0; 1..252 -> 1 + (97 * (c - 1)) // 251; 253 -> 99; 254 -> 100; 255 -> -1.
    """
    arr = np.asarray(costs)
    if arr.dtype != np.uint8:
        if arr.size and (arr.min() < 0 or arr.max() > 255):
            bad = arr[(arr < 0) | (arr > 255)].flat[0]
            raise CostmapError(f"cost {bad} is outside 0..255")
        arr = arr.astype(np.uint8)
    if arr.ndim == 2 and arr.size and arr.flags.c_contiguous:
        # A costmap grid: OpenCV's table lookup, much cheaper than numpy's fancy indexing.
        return cv2.LUT(arr, _COST_TO_OCC_U8).view(np.int8)
    return _COST_TO_OCC[arr]


def occupancy_to_cost(values: np.ndarray) -> np.ndarray:
    """Published OccupancyGrid values (-1..100) -> internal costs (uint8).

    The inverse used when reading a costmap_2d grid: -1 -> 255, 100 -> 254, 99 -> 253, 0 -> 0,
    1..98 -> the smallest internal cost that publishes as that value, so
    ``cost_to_occupancy(occupancy_to_cost(v)) == v`` for every valid ``v``.
    Raises CostmapError (a ValueError) naming the first value outside -1..100.
    """
    arr = np.asarray(values)
    if arr.dtype.kind not in "iu":
        raise CostmapError(f"occupancy values must be integers, got dtype {arr.dtype}")
    if arr.size:
        wide = arr.astype(np.int64)
        bad = (wide < -1) | (wide > 100)
        if bad.any():
            raise CostmapError(f"occupancy value {int(wide[bad].flat[0])} is outside -1..100")
        return _OCC_TO_COST[wide + 1]
    return np.zeros(arr.shape, dtype=np.uint8)


def inflation_cost(
    distance_m: float,
    inscribed_radius: float,
    inflation_radius: float,
    cost_scaling_factor: float,
) -> int:
    """costmap_2d's InflationLayer::computeCost for a cell ``distance_m`` from a lethal cell.

    0 -> LETHAL; <= inscribed -> INSCRIBED; <= inflation_radius ->
    floor(252 * exp(-cost_scaling_factor * (d - inscribed))); beyond -> FREE_SPACE (which the
    layer then treats as "leave the cell unchanged").
    """
    if distance_m <= 0.0:
        return LETHAL
    if distance_m <= inscribed_radius + _RADIUS_EPS:
        return INSCRIBED
    if distance_m <= inflation_radius + _RADIUS_EPS:
        factor = math.exp(-cost_scaling_factor * (distance_m - inscribed_radius))
        return int((INSCRIBED - 1) * factor)
    return FREE_SPACE


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


def _check_positive(name: str, value: Any, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise CostmapError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or v < 0.0 or (v == 0.0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise CostmapError(f"{name} must be finite and {bound}, got {value!r}")
    return v


def _segment_distance(px: float, py: float, a: Sequence[float], b: Sequence[float]) -> float:
    ax, ay = a
    bx, by = b
    dx, dy = bx - ax, by - ay
    length2 = dx * dx + dy * dy
    t = 0.0 if length2 == 0.0 else max(0.0, min(1.0, ((px - ax) * dx + (py - ay) * dy) / length2))
    return math.hypot(ax + t * dx - px, ay + t * dy - py)


@dataclasses.dataclass
class CostmapConfig:
    """Local costmap parameters, named as in costmap_2d (``local_costmap/...``)."""

    width_m: float = 6.0
    """Window width in metres (costmap_2d ``width``); a whole number of cells."""
    height_m: float = 6.0
    """Window height in metres (costmap_2d ``height``); a whole number of cells."""
    resolution: float = 0.1
    """Metres per cell."""
    global_frame: str = "odom"
    """Frame the window lives in (the published ``header.frame_id``)."""
    robot_radius: float = 0.2
    """Circular robot radius in metres; used when ``footprint`` is not given."""
    footprint: Optional[List[Tuple[float, float]]] = None
    """Polygon ``[[x, y], ...]`` in the base frame; overrides ``robot_radius`` when set."""
    inflation_radius: float = 0.55
    """Inflation layer radius in metres."""
    cost_scaling_factor: float = 10.0
    """Exponential decay rate of the inflated cost beyond the inscribed radius (1/m)."""
    obstacle_range: float = 2.5
    """Only returns closer than this (metres) are marked."""
    raytrace_range: float = 3.0
    """Rays clear free space up to this distance (metres)."""
    track_unknown_space: bool = False
    """Unseen cells are NO_INFORMATION (255) instead of FREE_SPACE."""

    def __post_init__(self) -> None:
        self.resolution = _check_positive("resolution", self.resolution)
        for name in ("width_m", "height_m"):
            value = _check_positive(name, getattr(self, name))
            cells = value / self.resolution
            if round(cells) < 1 or abs(cells - round(cells)) > 1e-6:
                raise CostmapError(
                    f"{name} ({value}) must be a positive multiple of resolution "
                    f"({self.resolution})"
                )
            setattr(self, name, value)
        if not isinstance(self.global_frame, str) or not self.global_frame.strip():
            raise CostmapError(
                f"global_frame must be a non-empty string, got {self.global_frame!r}"
            )
        self.robot_radius = _check_positive("robot_radius", self.robot_radius, allow_zero=True)
        if self.footprint is not None:
            self.footprint = self._check_footprint(self.footprint)
        self.inflation_radius = _check_positive(
            "inflation_radius", self.inflation_radius, allow_zero=True
        )
        self.cost_scaling_factor = _check_positive(
            "cost_scaling_factor", self.cost_scaling_factor, allow_zero=True
        )
        self.obstacle_range = _check_positive("obstacle_range", self.obstacle_range)
        self.raytrace_range = _check_positive("raytrace_range", self.raytrace_range)
        if not isinstance(self.track_unknown_space, bool):
            raise CostmapError(
                f"track_unknown_space must be a bool, got {self.track_unknown_space!r}"
            )

    @staticmethod
    def _check_footprint(footprint: Any) -> List[Tuple[float, float]]:
        try:
            points = [(float(p[0]), float(p[1])) for p in footprint if len(p) == 2]
            ok = len(points) == len(footprint)
        except (TypeError, ValueError, IndexError):
            ok = False
        if not ok or len(points) < 3:
            raise CostmapError(
                f"footprint must be a list of at least 3 [x, y] points, got {footprint!r}"
            )
        if not all(math.isfinite(x) and math.isfinite(y) for x, y in points):
            raise CostmapError(f"footprint has a non-finite point: {footprint!r}")
        return points

    @classmethod
    def from_dict(cls, values: Mapping[str, Any], where: str = "costmap") -> CostmapConfig:
        """Build from a YAML/rosparam mapping; an unknown key or bad value names the key."""
        return load_dataclass(cls, values, where, error=CostmapError)

    @property
    def width_cells(self) -> int:
        return round(self.width_m / self.resolution)

    @property
    def height_cells(self) -> int:
        return round(self.height_m / self.resolution)

    @property
    def inscribed_radius(self) -> float:
        """Largest circle around the base origin inside the footprint (costmap_2d's)."""
        if self.footprint is None:
            return self.robot_radius
        pts = self.footprint
        return min(
            _segment_distance(0.0, 0.0, pts[i], pts[(i + 1) % len(pts)]) for i in range(len(pts))
        )

    @property
    def circumscribed_radius(self) -> float:
        """Smallest circle around the base origin that holds the footprint."""
        if self.footprint is None:
            return self.robot_radius
        return max(math.hypot(x, y) for x, y in self.footprint)


@dataclasses.dataclass
class ScanInput:
    """The parts of a sensor_msgs/LaserScan the costmap needs (angles in the sensor frame)."""

    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: np.ndarray

    def __post_init__(self) -> None:
        self.ranges = np.asarray(self.ranges, dtype=np.float32)
        if self.ranges.ndim != 1:
            raise CostmapError(f"ranges must be 1-D, got shape {self.ranges.shape}")
        for name in ("angle_min", "angle_increment", "range_min", "range_max"):
            value = getattr(self, name)
            if type(value) is float:  # the usual case, without the slow ABC checks below
                if not math.isfinite(value):
                    raise CostmapError(f"{name} must be finite, got {value!r}")
                continue
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise CostmapError(f"{name} must be a number, got {value!r}")
            if not math.isfinite(float(value)):
                raise CostmapError(f"{name} must be finite, got {value!r}")
            setattr(self, name, float(value))
        if self.range_min < 0.0 or self.range_max <= self.range_min:
            raise CostmapError(
                f"need 0 <= range_min < range_max, got range_min={self.range_min} "
                f"range_max={self.range_max}"
            )


# --------------------------------------------------------------------------------------------
# Update region helper (for map_msgs/OccupancyGridUpdate)
# --------------------------------------------------------------------------------------------


def grid_update_region(
    previous: np.ndarray, current: np.ndarray
) -> Optional[Tuple[int, int, int, int]]:
    """Bounding box ``(x, y, width, height)`` in cells of the cells that differ, or None.

    ``x`` is the column (mx) and ``y`` the row (my) of the box's first cell, as in
    map_msgs/OccupancyGridUpdate; the update's data is ``current[y:y+height, x:x+width]``
    flattened row-major. The grids must have the same shape (a changed size or origin needs a
    full grid instead).
    """
    prev = np.asarray(previous)
    cur = np.asarray(current)
    if prev.shape != cur.shape or cur.ndim != 2:
        raise CostmapError(
            f"grids must be 2-D with the same shape, got {prev.shape} and {cur.shape}"
        )
    diff = prev != cur
    rows = np.flatnonzero(diff.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(diff.any(axis=0))
    y0, y1 = int(rows[0]), int(rows[-1])
    x0, x1 = int(cols[0]), int(cols[-1])
    return x0, y0, x1 - x0 + 1, y1 - y0 + 1


# --------------------------------------------------------------------------------------------
# The costmap
# --------------------------------------------------------------------------------------------


def _shift_grid(grid: np.ndarray, dx: int, dy: int, fill: Any) -> np.ndarray:
    """New grid whose cell (j, i) is the old cell (j + dy, i + dx); cells that enter get fill."""
    h, w = grid.shape
    out = np.full_like(grid, fill)
    if abs(dx) >= w or abs(dy) >= h:
        return out
    src_x0, dst_x0 = max(dx, 0), max(-dx, 0)
    src_y0, dst_y0 = max(dy, 0), max(-dy, 0)
    cw, ch = w - abs(dx), h - abs(dy)
    out[dst_y0 : dst_y0 + ch, dst_x0 : dst_x0 + cw] = grid[
        src_y0 : src_y0 + ch, src_x0 : src_x0 + cw
    ]
    return out


_LINE_TABLES: Dict[Tuple[int, int], np.ndarray] = {}


def _line_table(reach: int, width: int) -> np.ndarray:
    """Cells of every Bresenham line from (0, 0) to (dx, dy), |dx|, |dy| <= reach.

    Row ``(dy + reach) * (2 * reach + 1) + (dx + reach)`` holds the flat offsets
    ``y * width + x`` of the line's cells in step order, padded with 0 (the start cell, which
    every line holds anyway) to ``reach + 1`` entries. Built once per (reach, width).
    """
    key = (reach, width)
    table = _LINE_TABLES.get(key)
    if table is not None:
        return table
    span = np.arange(-reach, reach + 1, dtype=np.int64)
    dy = np.repeat(span, span.size)
    dx = np.tile(span, span.size)
    adx, ady = np.abs(dx), np.abs(dy)
    x_major = adx >= ady
    major = np.where(x_major, adx, ady)
    minor = np.where(x_major, ady, adx)
    steps = np.arange(reach + 1)[None, :]
    safe_major = np.maximum(major, 1)[:, None]
    # costmap_2d's bresenham2D starts its error term at abs_da / 2; after i steps the minor
    # axis has advanced floor((abs_da / 2 + i * abs_db) / abs_da) cells.
    minor_off = (major[:, None] // 2 + steps * minor[:, None]) // safe_major
    x_off = np.where(x_major[:, None], steps, minor_off) * np.sign(dx)[:, None]
    y_off = np.where(x_major[:, None], minor_off, steps) * np.sign(dy)[:, None]
    offsets = y_off * width + x_off
    offsets[steps > major[:, None]] = 0
    # int32 halves the gather per scan; offsets stay far below 2**31 for any real window.
    table = offsets.astype(np.int32 if (reach + 1) * (width + 1) < 2**30 else np.int64)
    _LINE_TABLES[key] = table
    return table


class LocalCostmap:
    """costmap_2d-compatible rolling window: obstacle layer + inflation layer.

    Grids are ``(height, width)`` arrays, row 0 at the lowest y, so cell ``(mx, my)`` is
    ``grid[my, mx]`` and ``grid.ravel()[my * width + mx]``, the OccupancyGrid layout.
    The origin (corner of cell (0, 0)) always lies on the global lattice of whole cells from
    (0, 0), so it never drifts however far the robot drives.
    """

    def __init__(self, config: Optional[CostmapConfig] = None) -> None:
        self.config = config if config is not None else CostmapConfig()
        cfg = self.config
        self.width = cfg.width_cells
        self.height = cfg.height_cells
        self.resolution = cfg.resolution
        self._default = NO_INFORMATION if cfg.track_unknown_space else FREE_SPACE
        # Origin in whole cells of the global lattice: centred on (0, 0) until the first update,
        # with costmap_2d's truncation toward zero.
        self._cell_ox = int(-cfg.width_m / 2.0 / cfg.resolution)
        self._cell_oy = int(-cfg.height_m / 2.0 / cfg.resolution)
        self._obstacles = np.full((self.height, self.width), self._default, dtype=np.uint8)
        self._marked_this_cycle = np.zeros((self.height, self.width), dtype=bool)
        self._costs = self._obstacles.copy()
        self._inflation_lut = self._build_inflation_lut()
        # The table over all 256 uint8 indices (k beyond the radius -> its last, FREE entry),
        # for OpenCV's lookup; None when the radius reaches past k = 255 cells^2.
        self._inflation_lut_u8: Optional[np.ndarray] = None
        if self._inflation_lut.size <= 256:
            last = self._inflation_lut.size - 1
            self._inflation_lut_u8 = self._inflation_lut[np.minimum(np.arange(256), last)]
        # Beam angle offsets (angle_increment * index) of the last scan layout seen.
        self._beam_key: Optional[Tuple[float, int]] = None
        self._beam_offsets = np.zeros(0)
        # Longest line (cells along its major axis) that ray clearing looks up; grows on demand.
        self._line_reach = min(
            max(self.width, self.height) - 1, math.ceil(cfg.raytrace_range / cfg.resolution) + 1
        )

    # -- geometry ------------------------------------------------------------------------------

    @property
    def origin(self) -> Tuple[float, float]:
        """World (x, y) of the corner of cell (0, 0): OccupancyGrid ``info.origin``."""
        return self._cell_ox * self.resolution, self._cell_oy * self.resolution

    @property
    def costs(self) -> np.ndarray:
        """Master grid (uint8, height x width) from the last ``compute_costs``."""
        return self._costs

    @property
    def obstacles(self) -> np.ndarray:
        """Obstacle layer (LETHAL / FREE_SPACE / NO_INFORMATION), before inflation."""
        return self._obstacles

    def occupancy(self) -> np.ndarray:
        """The master grid as OccupancyGrid values (int8, height x width)."""
        return cost_to_occupancy(self._costs)

    def world_to_map(self, wx: float, wy: float) -> Optional[Tuple[int, int]]:
        """Cell ``(mx, my)`` holding the world point, or None outside the window."""
        mx, my = self.world_to_map_no_bounds(wx, wy)
        if 0 <= mx < self.width and 0 <= my < self.height:
            return mx, my
        return None

    def world_to_map_no_bounds(self, wx: float, wy: float) -> Tuple[int, int]:
        """``mx = floor((wx - ox) / res)``, also for points outside the window."""
        ox, oy = self.origin
        return math.floor((wx - ox) / self.resolution), math.floor((wy - oy) / self.resolution)

    def map_to_world(self, mx: int, my: int) -> Tuple[float, float]:
        """World (x, y) of the centre of cell (mx, my)."""
        ox, oy = self.origin
        return ox + (mx + 0.5) * self.resolution, oy + (my + 0.5) * self.resolution

    # -- rolling window -----------------------------------------------------------------------

    def update_origin(self, robot_x: float, robot_y: float) -> bool:
        """Recentre the window on the robot by whole cells; True when the origin moved.

        As costmap_2d's ``updateOrigin``: the cell shift is the truncated (toward zero) number
        of cells between the wanted and the current origin; the overlapping part is kept and the
        cells that enter the window start as FREE_SPACE (NO_INFORMATION when tracking unknown).
        """
        if not (math.isfinite(robot_x) and math.isfinite(robot_y)):
            raise CostmapError(f"robot position must be finite, got ({robot_x}, {robot_y})")
        cfg = self.config
        ox, oy = self.origin
        dx = int((robot_x - cfg.width_m / 2.0 - ox) / self.resolution)
        dy = int((robot_y - cfg.height_m / 2.0 - oy) / self.resolution)
        if dx == 0 and dy == 0:
            return False
        self._obstacles = _shift_grid(self._obstacles, dx, dy, self._default)
        self._marked_this_cycle = _shift_grid(self._marked_this_cycle, dx, dy, False)
        self._costs = _shift_grid(self._costs, dx, dy, self._default)
        self._cell_ox += dx
        self._cell_oy += dy
        return True

    def retuned(self, config: CostmapConfig) -> LocalCostmap:
        """This costmap under `config` (dynamic reconfigure): with the same window (size,
        resolution, unknown tracking) the obstacle layer and the origin carry over and the
        costs are inflated anew, as costmap_2d re-inflates; another window starts empty, as
        costmap_2d's resize does."""
        fresh = LocalCostmap(config)
        same_window = (
            fresh.width == self.width
            and fresh.height == self.height
            and fresh.resolution == self.resolution
            and fresh._default == self._default
        )
        if same_window:
            fresh._obstacles = self._obstacles.copy()
            fresh._cell_ox, fresh._cell_oy = self._cell_ox, self._cell_oy
            fresh.compute_costs()
        return fresh

    def reset(self) -> None:
        """Forget every observation (the window stays where it is)."""
        self._obstacles.fill(self._default)
        self._marked_this_cycle.fill(False)
        self._costs = self._obstacles.copy()

    # -- obstacle layer -----------------------------------------------------------------------

    def mark_and_clear(self, scan: ScanInput, sensor_pose: Tuple[float, float, float]) -> None:
        """Ray-trace one scan into the obstacle layer; ``sensor_pose`` is (x, y, yaw) in the
        costmap's global frame.

        Per beam (REP 117):

        * ``range_min <= r <= range_max``: a return; cells from the sensor up to
          ``min(r, raytrace_range)`` are cleared, and the hit cell is marked LETHAL when
          ``r < obstacle_range``;
        * ``+inf`` or a finite ``r > range_max``: no return; clear up to
          ``min(range_max, raytrace_range)`` (costmap_2d's ``inf_is_valid`` replaces +inf by
          range_max), mark nothing;
        * ``-inf``, NaN, or ``r < range_min``: invalid, ignored.

        Clearing uses Bresenham lines between cells (like costmap_2d's ``raytraceLine``), the
        end cell included, with rays cut at the window's edge. When the sensor is outside the
        window nothing is cleared (costmap_2d skips such clearing observations too).
        """
        if not isinstance(scan, ScanInput):
            raise CostmapError(f"scan must be a ScanInput, got {type(scan).__name__}")
        sx, sy, syaw = (float(v) for v in sensor_pose)
        if not (math.isfinite(sx) and math.isfinite(sy) and math.isfinite(syaw)):
            raise CostmapError(f"sensor pose must be finite, got {tuple(sensor_pose)}")
        cfg = self.config
        ranges = scan.ranges.astype(np.float64)
        n = ranges.size
        if n == 0:
            return
        if self._beam_key != (scan.angle_increment, n):
            self._beam_key = (scan.angle_increment, n)
            self._beam_offsets = scan.angle_increment * np.arange(n)
        angles = syaw + scan.angle_min + self._beam_offsets
        cos_a, sin_a = np.cos(angles), np.sin(angles)

        # Comparisons are False for NaN and the range bounds are finite, so returns
        # (range_min <= r <= range_max) and no-returns (+inf, or finite r > range_max)
        # together are exactly the beams with r >= range_min.
        with np.errstate(invalid="ignore"):
            clearing = ranges >= scan.range_min
            hit = clearing & (ranges <= scan.range_max)
        free_len = min(scan.range_max, cfg.raytrace_range)
        # Hits on a surface that lies exactly on a cell edge (walls on the lattice are common)
        # would fall on either side by float noise; clearing stops just short of the hit and
        # marking takes the cell just beyond it, so such hits always land the same way.
        ox, oy = self.origin
        res = self.resolution
        fx0, fy0 = (sx - ox) / res, (sy - oy) / res
        if clearing.any() and 0.0 <= fx0 < self.width and 0.0 <= fy0 < self.height:
            cleared = ranges[clearing]
            clear_len = np.where(
                hit[clearing], np.minimum(cleared - _EDGE_NUDGE, cfg.raytrace_range), free_len
            )
            self._clear_rays(fx0, fy0, cos_a[clearing], sin_a[clearing], clear_len / res)

        mark = hit & (ranges < cfg.obstacle_range)
        if mark.any():
            reach = ranges[mark] + _EDGE_NUDGE
            hx = np.floor(fx0 + reach * cos_a[mark] / res).astype(np.int64)
            hy = np.floor(fy0 + reach * sin_a[mark] / res).astype(np.int64)
            inside = (hx >= 0) & (hx < self.width) & (hy >= 0) & (hy < self.height)
            hx, hy = hx[inside], hy[inside]
            self._obstacles[hy, hx] = LETHAL
            self._marked_this_cycle[hy, hx] = True

    def mark_points(self, points: np.ndarray) -> int:
        """Mark world points (N, 2) LETHAL in the obstacle layer; returns how many fell inside.

        For obstacles known without a scan (a static layer, tests); they count as marked in
        the current cycle, like scan hits.
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if not np.isfinite(pts).all():
            raise CostmapError("points must be finite")
        ox, oy = self.origin
        mx = np.floor((pts[:, 0] - ox) / self.resolution).astype(np.int64)
        my = np.floor((pts[:, 1] - oy) / self.resolution).astype(np.int64)
        inside = (mx >= 0) & (mx < self.width) & (my >= 0) & (my < self.height)
        self._obstacles[my[inside], mx[inside]] = LETHAL
        self._marked_this_cycle[my[inside], mx[inside]] = True
        return int(inside.sum())

    def _clear_rays(
        self, fx0: float, fy0: float, cos_a: np.ndarray, sin_a: np.ndarray, length: np.ndarray
    ) -> None:
        """Clear Bresenham lines from the sensor cell to each ray's end cell (cell units)."""
        w, h = self.width, self.height
        # Cut each ray at the window edge (just inside it) so its end cell is in the grid; a
        # ray along an axis never reaches the edges across it.
        with np.errstate(divide="ignore", invalid="ignore"):
            tx = np.where(cos_a > 0, w - 1e-6 - fx0, -fx0) / cos_a
            ty = np.where(sin_a > 0, h - 1e-6 - fy0, -fy0) / sin_a
        tx[cos_a == 0] = np.inf
        ty[sin_a == 0] = np.inf
        t = np.minimum(length, np.minimum(tx, ty))
        x0, y0 = int(fx0), int(fy0)
        x1 = np.floor(fx0 + t * cos_a).astype(np.int64)
        y1 = np.floor(fy0 + t * sin_a).astype(np.int64)
        dx = np.minimum(np.maximum(x1, 0), w - 1) - x0
        dy = np.minimum(np.maximum(y1, 0), h - 1) - y0
        # A line's cells depend only on (dx, dy), so they come from a table instead of being
        # rebuilt for every beam; neighbouring beams often end in the same cell, so each end
        # cell is looked up once.
        reach = max(int(np.abs(dx).max()), int(np.abs(dy).max()))
        if reach > self._line_reach:
            self._line_reach = reach
        r = self._line_reach
        side = 2 * r + 1
        ends = np.zeros(side * side, dtype=bool)
        ends[(dy + r) * side + (dx + r)] = True
        cells = _line_table(r, w)[np.flatnonzero(ends)].ravel() + (y0 * w + x0)

        # Cells marked in this cycle keep their mark (see the module docstring).
        clear = np.zeros(w * h, dtype=bool)
        clear[cells] = True
        clear &= ~self._marked_this_cycle.reshape(-1)
        self._obstacles.reshape(-1)[clear] = FREE_SPACE

    # -- inflation layer ----------------------------------------------------------------------

    def _build_inflation_lut(self) -> np.ndarray:
        """Cost by squared cell distance k (cells^2): index k, last entry = beyond the radius."""
        cfg = self.config
        reach = cfg.inflation_radius + _RADIUS_EPS
        k_max = math.floor((reach / cfg.resolution) ** 2 + 1e-6)
        lut = np.zeros(k_max + 2, dtype=np.uint8)
        for k in range(k_max + 1):
            lut[k] = inflation_cost(
                math.sqrt(k) * cfg.resolution,
                cfg.inscribed_radius,
                cfg.inflation_radius,
                cfg.cost_scaling_factor,
            )
        return lut

    def cell_distances_to_lethal(self) -> np.ndarray:
        """Euclidean distance (cells, float32) from each cell centre to the nearest LETHAL one.

        ``cv2.distanceTransform`` with ``DIST_L2`` / ``DIST_MASK_PRECISE`` is an exact EDT, so
        distances are sqrt(dx^2 + dy^2) for whole dx, dy. With no lethal cell: +inf everywhere.
        """
        lethal = self._obstacles == LETHAL
        if not lethal.any():
            return np.full(lethal.shape, np.inf, dtype=np.float32)
        src = np.where(lethal, 0, 1).astype(np.uint8)
        return cv2.distanceTransform(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)

    def compute_costs(self) -> np.ndarray:
        """Apply the inflation layer to the obstacle layer; returns (and stores) ``costs``.

        The result is a fresh array every call, so the previous one can be kept for
        ``grid_update_region``. Also ends the current sensor cycle (see ``mark_and_clear``).
        """
        obstacles = self._obstacles
        self._marked_this_cycle.fill(False)
        not_lethal = obstacles != LETHAL
        if not_lethal.all():
            self._costs = obstacles.copy()
            return self._costs
        dist = cv2.distanceTransform(not_lethal.view(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        lut = self._inflation_lut
        if self._inflation_lut_u8 is not None:
            # The same lookup by rint(d^2) in OpenCV: exact EDT distances are square roots of
            # whole numbers, so d^2 is within 1e-3 of one and rounds the same either way;
            # convertScaleAbs saturates at 255, where the extended table is already FREE.
            k = cv2.convertScaleAbs(cv2.multiply(dist, dist))
            inflated = cv2.LUT(k, self._inflation_lut_u8)
        else:
            k = np.minimum(np.rint(dist * dist), lut.size - 1).astype(np.intp)
            inflated = lut[k]
        costs = np.maximum(obstacles, inflated)
        unknown = obstacles == NO_INFORMATION
        if unknown.any():
            # costmap_2d (inflate_unknown false): unknown stays unknown unless >= INSCRIBED.
            costs[unknown] = np.where(
                inflated[unknown] >= INSCRIBED, inflated[unknown], NO_INFORMATION
            )
        self._costs = costs
        return costs
