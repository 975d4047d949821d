"""The policy input: the one function both training and the robot use.

An observation is three stacked egocentric maps plus a 4-vector (DESIGN.md section 5)::

    maps    float32 (history, size, size)  oldest .. newest, values in [0, 1]
    vector  float32 (4,)                   (goal x, goal y, v, w), robot frame, SI units
            float32 (5,)                   ... and the time since progress, in [0, 1]
                                           (only with ``progress_horizon`` > 0)

Conventions (REP 103 frames; everything below is tested in ``tests/test_observation.py``):

* **Input grid** is an ``nav_msgs/OccupancyGrid`` as a ``(height, width)`` integer array:
  ``grid[my, mx]``, row 0 is the lowest y, ``origin_xy`` is the corner of cell (0, 0), values
  -1 (unknown) .. 100 (lethal). The robot pose and the path must already be expressed in the
  grid's frame (``header.frame_id`` of the costmap, usually ``odom``); transforming the plan
  from ``map`` to that frame is the caller's job (the ROS adapter does it with tf).
* **Output image** is "forward is up", like a top-down view in the robot frame: row 0 is the
  far side ahead (+x), column 0 is the far left (+y). The pixel whose centre is the robot is
  ``(c, c)`` with ``c = size // 2``; pixel ``(r, u)`` has its centre at robot-frame
  ``x = (c - r) * resolution``, ``y = (c - u) * resolution``. So with the defaults an obstacle
  1 m ahead lands in row 20, column 30; 1 m to the left in row 30, column 20. The window
  covers x in [-2.95, 3.05] m and y in [-2.95, 3.05] m (one more row ahead than behind).
* **Sampling** is nearest-neighbour (``cv2.INTER_NEAREST``) of the raw cost values, then a
  lookup table normalises them. Nearest keeps a lethal cell lethal (1.0) at every rotation,
  where bilinear interpolation would smear a one-cell obstacle into a grey blob worth half a
  lethal cell, and it picks exactly the cell ``floor((p - origin) / resolution)`` that
  costmap_2d's ``worldToMap`` picks.
* **Values**: ``cost / 100`` for 0..100; unknown (-1) and everything outside the grid become
  ``unknown_value`` (default 0.0, i.e. free, which is what costmap_2d publishes for unknown
  space with its default ``track_unknown_space: false``, so a robot gives the same input
  with either setting).
* **Footprint** (the paper draws the robot's shape in): pixels whose centre lies inside the
  footprint are raised to at least ``footprint_value`` (default 0.5: distinct from lethal and
  from free). A lethal cell under the robot stays 1.0, so an actual overlap is still visible.
* **Local goal**: the point ``lookahead`` metres of arc length along the path, measured from
  the path point closest to the robot (poses behind it are pruned); the last pose if the
  path is shorter. The default 2.0 m is inside the paper's 2-3 m and keeps the goal inside
  the 3 m the window sees ahead. The point is interpolated between poses, so a sparse
  path does not make the goal jump.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, fields
from typing import Any, Deque, Dict, List, Mapping, Optional, Sequence, Tuple

import cv2
import numpy as np

from box2d_sim.config import load_dataclass

__all__ = [
    "Observation",
    "ObservationBuilder",
    "ObservationConfig",
    "ObservationError",
    "egocentric_map",
    "footprint_mask",
    "local_goal",
    "observation_to_image",
    "point_in_polygon",
]


class ObservationError(ValueError):
    """An input to the observation (config, grid, pose, path, velocity) is invalid."""


def _finite(value: Any, name: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ObservationError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(out):
        raise ObservationError(f"{name} must be finite, got {out}")
    return out


def _finite_vector(value: Any, n: int, name: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ObservationError(f"{name} must be {n} numbers, got {value!r}") from None
    if arr.shape != (n,):
        raise ObservationError(f"{name} must have shape ({n},), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ObservationError(f"{name} must be finite, got {arr.tolist()}")
    return arr


@dataclass(frozen=True)
class ObservationConfig:
    """How the policy input is made. Travels inside every checkpoint."""

    size: int = 60
    """Side of each egocentric map, pixels."""
    resolution: float = 0.1
    """Metres per pixel of the egocentric map (6 x 6 m with the defaults)."""
    history: int = 3
    """Number of stacked maps (the newest last)."""
    lookahead: float = 2.0
    """Local goal distance along the path, metres."""
    footprint_radius: float = 0.2
    """Robot radius, metres; used when ``footprint`` is None."""
    footprint: Optional[List[List[float]]] = None
    """Footprint polygon ``[[x, y], ...]`` in the robot frame, metres (overrides the radius)."""
    footprint_value: float = 0.5
    """Value the footprint is drawn with (in [0, 1]); cells keep a larger cost."""
    unknown_value: float = 0.0
    """Value of unknown cells (-1) and of everything outside the grid (in [0, 1])."""
    visible_local_goal: bool = False
    """Pull the local goal back along the path to the last point the robot can see: the
    straight line to it crosses no lethal cell of the costmap. Without it, a path that wraps
    around a thin wall puts the goal 2 m of arc on, just behind the wall."""
    progress_horizon: int = 0
    """Control periods after which the time-since-progress input reads 1 (0: no such input,
    the paper's 4-vector). Why: a stalled robot sees the same maps, goal and velocity every
    period, so a greedy Markov policy repeats its choice until the step limit; this input
    is the one thing that changes while it stands."""
    progress_step: float = 0.1
    """Metres the path still to go must fall below its lowest value to count as progress."""

    def __post_init__(self) -> None:
        if isinstance(self.size, bool) or not isinstance(self.size, (int, np.integer)):
            raise ObservationError(f"size must be an integer, got {self.size!r}")
        if self.size < 8:
            raise ObservationError(f"size must be >= 8, got {self.size}")
        if isinstance(self.history, bool) or not isinstance(self.history, (int, np.integer)):
            raise ObservationError(f"history must be an integer, got {self.history!r}")
        if self.history < 1:
            raise ObservationError(f"history must be >= 1, got {self.history}")
        if not isinstance(self.visible_local_goal, (bool, np.bool_)):
            raise ObservationError(
                f"visible_local_goal must be true or false, got {self.visible_local_goal!r}"
            )
        object.__setattr__(self, "visible_local_goal", bool(self.visible_local_goal))
        horizon = self.progress_horizon
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)):
            raise ObservationError(f"progress_horizon must be an integer, got {horizon!r}")
        if horizon < 0:
            raise ObservationError(f"progress_horizon must be >= 0 (0: off), got {horizon}")
        object.__setattr__(self, "progress_horizon", int(horizon))
        object.__setattr__(self, "size", int(self.size))
        object.__setattr__(self, "history", int(self.history))
        for name in ("resolution", "lookahead", "footprint_radius", "progress_step"):
            value = _finite(getattr(self, name), name)
            if value <= 0.0:
                raise ObservationError(f"{name} must be > 0, got {value}")
            object.__setattr__(self, name, value)
        for name in ("footprint_value", "unknown_value"):
            value = _finite(getattr(self, name), name)
            if not 0.0 <= value <= 1.0:
                raise ObservationError(f"{name} must be in [0, 1], got {value}")
            object.__setattr__(self, name, value)
        if self.footprint is not None:
            try:
                poly = np.asarray(self.footprint, dtype=np.float64)
            except (TypeError, ValueError):
                raise ObservationError(
                    f"footprint must be a list of [x, y] points, got {self.footprint!r}"
                ) from None
            if poly.ndim != 2 or poly.shape[1] != 2 or poly.shape[0] < 3:
                raise ObservationError(
                    f"footprint must be at least 3 [x, y] points, got shape {poly.shape}"
                )
            if not np.all(np.isfinite(poly)):
                raise ObservationError("footprint points must be finite")
            object.__setattr__(self, "footprint", poly.tolist())

    @property
    def centre(self) -> int:
        """Row and column of the pixel centred on the robot."""
        return self.size // 2

    @property
    def vector_dim(self) -> int:
        """Length of the observation vector: 4, or 5 with the time since progress."""
        return 5 if self.progress_horizon > 0 else 4

    def to_dict(self) -> Dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "observation") -> ObservationConfig:
        """From a YAML block or a checkpoint header; ObservationError names a bad key."""
        return load_dataclass(cls, data, where, error=ObservationError)


@dataclass(frozen=True)
class Observation:
    """One policy input."""

    maps: np.ndarray
    """float32 (history, size, size), oldest first, values in [0, 1]."""
    vector: np.ndarray
    """float32 (4,): local goal x, y (robot frame, m), v (m/s), w (rad/s); (5,) with the time
    since progress last (ObservationConfig.progress_horizon)."""

    @property
    def goal(self) -> Tuple[float, float]:
        return float(self.vector[0]), float(self.vector[1])


# --------------------------------------------------------------------------- geometry

LETHAL_OCCUPANCY = 100
"""OccupancyGrid value of a lethal cell (costmap_2d's 254); 99 is the inscribed zone."""


def point_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd test of ``points`` (N, 2) against ``polygon`` (M, 2); boolean (N,)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    poly = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
    x = pts[:, 0:1]
    y = pts[:, 1:2]
    x0 = poly[:, 0][None, :]
    y0 = poly[:, 1][None, :]
    x1 = np.roll(poly[:, 0], -1)[None, :]
    y1 = np.roll(poly[:, 1], -1)[None, :]
    crosses = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    hits = crosses & (x < x_at)
    return (np.count_nonzero(hits, axis=1) % 2) == 1


def footprint_mask(cfg: ObservationConfig) -> np.ndarray:
    """Boolean (size, size): pixels of the egocentric map whose centre is in the footprint.

    The robot's own pixel is always included, so a footprint smaller than a pixel still shows.
    """
    c = cfg.centre
    idx = np.arange(cfg.size, dtype=np.float64)
    xs = (c - idx)[:, None] * cfg.resolution  # by row
    ys = (c - idx)[None, :] * cfg.resolution  # by column
    xx, yy = np.broadcast_arrays(xs, ys)
    if cfg.footprint is None:
        r = cfg.footprint_radius
        mask = xx * xx + yy * yy <= r * r * (1.0 + 1e-9)
    else:
        pts = np.stack([xx.ravel(), yy.ravel()], axis=1)
        mask = point_in_polygon(pts, np.asarray(cfg.footprint)).reshape(cfg.size, cfg.size)
    mask = np.array(mask, dtype=bool)
    mask[c, c] = True
    return mask


def _value_lut(cfg: ObservationConfig) -> np.ndarray:
    """float32 (256,), indexed by the uint8 view of an int8 cost."""
    lut = np.ones(256, dtype=np.float32)
    lut[0:101] = np.arange(101, dtype=np.float32) / np.float32(100.0)
    lut[255] = cfg.unknown_value  # int8 -1
    return lut


def _check_grid(grid: Any) -> np.ndarray:
    arr = np.asarray(grid)
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ObservationError(f"grid must be a 2-D (height, width) array, got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.integer):
        raise ObservationError(f"grid must hold integer cost values, got dtype {arr.dtype}")
    if arr.dtype == np.int8 and arr.flags.c_contiguous:
        # OccupancyGrid data as published: one OpenCV pass gives both bounds.
        lo_f, hi_f, _, _ = cv2.minMaxLoc(arr)
        lo, hi = int(lo_f), int(hi_f)
    else:
        lo = int(arr.min())
        hi = int(arr.max())
    if lo < -1 or hi > 100:
        raise ObservationError(f"grid values must be in -1..100, got min {lo}, max {hi}")
    return np.ascontiguousarray(arr, dtype=np.int8)


def _grid_affine(
    resolution: float,
    origin_xy: np.ndarray,
    robot_pose: np.ndarray,
    cfg: ObservationConfig,
) -> np.ndarray:
    """2x3 map from output pixel (col u, row r) to grid pixel (col, row), for WARP_INVERSE_MAP.

    Grid pixel coordinates are integer at cell centres, so nearest rounding of
    ``(p - origin) / resolution - 0.5`` picks cell ``floor((p - origin) / resolution)``.
    """
    px, py, yaw = (float(v) for v in robot_pose)
    ox, oy = (float(v) for v in origin_xy)
    cos = math.cos(yaw)
    sin = math.sin(yaw)
    k = cfg.resolution / resolution
    cs = cfg.centre * k
    # robot frame: x = (c - r) * s, y = (c - u) * s; grid frame: R(yaw) [x, y] + p
    return np.array(
        [
            [sin * k, -cos * k, (px - ox) / resolution - 0.5 + cs * (cos - sin)],
            [-cos * k, -sin * k, (py - oy) / resolution - 0.5 + cs * (sin + cos)],
        ],
        dtype=np.float64,
    )


def _egocentric(
    grid: np.ndarray,
    resolution: float,
    origin_xy: np.ndarray,
    robot_pose: np.ndarray,
    cfg: ObservationConfig,
    lut: np.ndarray,
    footprint: _Footprint,
) -> np.ndarray:
    m = _grid_affine(resolution, origin_xy, robot_pose, cfg)
    codes = cv2.warpAffine(
        grid.view(np.uint8),
        m,
        (cfg.size, cfg.size),
        flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=255,  # int8 -1: outside the grid is unknown
    )
    # cv2.LUT is a plain table lookup like lut[codes], without numpy's index conversion.
    out = cv2.LUT(codes, lut)
    out.reshape(-1)[footprint.pixels] = footprint.lut[codes.reshape(-1)[footprint.pixels]]
    return out


class _Footprint:
    """The footprint drawn as lookups: its pixels (flat indices) and the value table there,
    max(lut, footprint_value), which is what raising those pixels gives."""

    __slots__ = ("lut", "pixels")

    def __init__(self, mask: np.ndarray, lut: np.ndarray, cfg: ObservationConfig) -> None:
        self.pixels = np.flatnonzero(mask)
        self.lut = np.maximum(lut, np.float32(cfg.footprint_value))


def egocentric_map(
    grid: np.ndarray,
    resolution: float,
    origin_xy: Sequence[float],
    robot_pose: Sequence[float],
    cfg: Optional[ObservationConfig] = None,
) -> np.ndarray:
    """The grid around ``robot_pose`` (x, y, yaw in the grid frame) as float32 (size, size).

    Forward is up (row 0 = ahead), left is left (column 0 = +y); see the module docstring.
    """
    cfg = cfg or ObservationConfig()
    arr = _check_grid(grid)
    res = _finite(resolution, "resolution")
    if res <= 0.0:
        raise ObservationError(f"resolution must be > 0, got {res}")
    origin = _finite_vector(origin_xy, 2, "origin")
    pose = _finite_vector(robot_pose, 3, "robot_pose")
    lut = _value_lut(cfg)
    return _egocentric(arr, res, origin, pose, cfg, lut, _Footprint(footprint_mask(cfg), lut, cfg))


# --------------------------------------------------------------------------- local goal


def _check_path(path: Any) -> np.ndarray:
    try:
        arr = np.asarray(path, dtype=np.float64)
    except (TypeError, ValueError):
        raise ObservationError("path must be an (N, 2) array of positions") from None
    if arr.ndim != 2 or arr.shape[1] < 2:
        raise ObservationError(f"path must be an (N, 2) array, got shape {arr.shape}")
    if arr.shape[0] == 0:
        raise ObservationError("path is empty")
    arr = arr[:, :2]
    if not np.all(np.isfinite(arr)):
        raise ObservationError("path must be finite")
    return arr


class _PathGeometry:
    """What the local-goal search needs of a path, computed once per path (a plan is kept for
    many control periods): segment starts, vectors, squared and plain lengths."""

    __slots__ = ("delta", "len2", "lengths", "points", "start")

    def __init__(self, points: np.ndarray) -> None:
        self.points = points
        self.start = points[:-1]
        self.delta = points[1:] - self.start
        self.len2 = np.einsum("ij,ij->i", self.delta, self.delta)
        self.lengths = np.hypot(self.delta[:, 0], self.delta[:, 1])


class _LineOfSight:
    """Which straight lines from the robot cross a lethal cell of a costmap grid.

    Lines are sampled every half cell, so no cell a line passes through by more than a sliver
    is missed; cells outside the grid count as free (as unknown space does in the maps).
    """

    __slots__ = ("grid", "origin", "resolution")

    def __init__(self, grid: np.ndarray, resolution: float, origin: np.ndarray) -> None:
        self.grid, self.resolution, self.origin = grid, resolution, origin

    def clear(self, start: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """(M,) bool: the segment start -> ends[i] crosses no lethal cell."""
        ends = np.atleast_2d(ends)
        longest = float(np.max(np.hypot(*(ends - start).T), initial=0.0))
        n = max(2, math.ceil(longest / (0.5 * self.resolution)) + 1)
        t = np.linspace(0.0, 1.0, n)
        pts = start + (ends - start)[:, None, :] * t[None, :, None]  # (M, n, 2)
        cells = np.floor((pts - self.origin) / self.resolution).astype(np.int64)
        h, w = self.grid.shape
        inside = (cells[..., 0] >= 0) & (cells[..., 0] < w) & (cells[..., 1] >= 0)
        inside &= cells[..., 1] < h
        lethal = np.zeros(inside.shape, dtype=bool)
        lethal[inside] = self.grid[cells[..., 1][inside], cells[..., 0][inside]] >= LETHAL_OCCUPANCY
        return ~lethal.any(axis=1)

    def last_visible(self, start: np.ndarray, arc: np.ndarray) -> Optional[np.ndarray]:
        """The farthest point of ``arc`` (points in path order) before the path first goes out
        of sight; None when even its first point is hidden."""
        visible = self.clear(start, arc)
        if visible.all():
            return arc[-1]
        hidden = int(np.argmin(visible))
        if hidden == 0:
            return None
        # Between the last visible vertex and the first hidden one the path is straight:
        # bisect it, so a sparse plan does not pull the goal back by a whole segment.
        seen, lost = arc[hidden - 1], arc[hidden]
        lo, hi = 0.0, 1.0
        for _ in range(8):
            mid = 0.5 * (lo + hi)
            if self.clear(start, seen + mid * (lost - seen))[0]:
                lo = mid
            else:
                hi = mid
        return seen + lo * (lost - seen)


def _local_goal(
    path: np.ndarray,
    pose: np.ndarray,
    lookahead: float,
    geometry: Optional[_PathGeometry] = None,
    sight: Optional[_LineOfSight] = None,
) -> Tuple[float, float, float]:
    """See :func:`local_goal`, plus the length of the path still to go (from the robot's
    projection to the last pose; the distance to a one-pose path); with ``sight``, the goal
    is the last point of the path within ``lookahead`` of arc that the robot sees
    (ObservationConfig.visible_local_goal)."""
    pos = pose[:2]
    if path.shape[0] == 1:
        target = path[0]
        remaining = float(np.hypot(*(target - pos)))
    else:
        geo = geometry if geometry is not None else _PathGeometry(path)
        a, d, seg_len2 = geo.start, geo.delta, geo.len2
        u = pos - a
        # The row sums of (pos - a) * d, added as numpy's reduction adds them (0 + x0 + x1).
        dot = (u[:, 0] * d[:, 0] + 0.0) + u[:, 1] * d[:, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(seg_len2 > 0.0, dot / seg_len2, 0.0)
        t = np.clip(t, 0.0, 1.0)
        proj = a + t[:, None] * d
        k = int(np.argmin(np.hypot(*(proj - pos).T)))  # first of equals: earliest on the path
        # Remaining path: the projection, then every pose after segment k; its segments are
        # the one from the projection on, then the path's own.
        first = proj[k]
        seg = np.concatenate([[np.hypot(*(path[k + 1] - first))], geo.lengths[k + 1 :]])
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        remaining = float(cum[-1])
        j = int(np.searchsorted(cum, lookahead, side="left"))
        if j >= path.shape[0] - k:
            target = path[-1]
            arc = np.vstack([first, path[k + 1 :]])
        elif j == 0:
            target = first
            arc = first[None, :]
        else:
            f = (lookahead - cum[j - 1]) / seg[j - 1]
            before = first if j == 1 else path[k + j - 1]
            target = before + f * (path[k + j] - before)
            arc = np.vstack([first, path[k + 1 : k + j], target])
        if sight is not None:
            visible = sight.last_visible(pos, arc)
            if visible is not None:  # else nothing of it is in sight: keep the arc's goal
                target = visible
    dx, dy = float(target[0] - pos[0]), float(target[1] - pos[1])
    cos = math.cos(pose[2])
    sin = math.sin(pose[2])
    return cos * dx + sin * dy, -sin * dx + cos * dy, remaining


def local_goal(
    path: np.ndarray, robot_pose: Sequence[float], lookahead: float
) -> Tuple[float, float]:
    """Local goal (x forward, y left) in the robot frame.

    ``path`` is (N, 2) (extra columns ignored) in the same frame as ``robot_pose``. The robot is
    projected onto the closest path segment; the goal is ``lookahead`` metres of arc length on
    from there (interpolated), or the last pose.
    """
    arr = _check_path(path)
    pose = _finite_vector(robot_pose, 3, "robot_pose")
    la = _finite(lookahead, "lookahead")
    if la < 0.0:
        raise ObservationError(f"lookahead must be >= 0, got {la}")
    gx, gy, _ = _local_goal(arr, pose, la)
    return gx, gy


# --------------------------------------------------------------------------- builder


class ObservationBuilder:
    """Keeps the map history and builds :class:`Observation` s.

    After :meth:`reset` (and at construction) the first :meth:`build` fills the whole history
    with its frame, so the first observation of an episode is ``[f0, f0, f0]``, the second
    ``[f0, f0, f1]``, then ``[f0, f1, f2]``. Every input is checked before the history is
    touched: a rejected input leaves the history (and the time since progress) as it was.
    Call :meth:`build` once per control period: the time since progress counts builds.
    """

    def __init__(self, cfg: Optional[ObservationConfig] = None) -> None:
        self.cfg = cfg or ObservationConfig()
        self._lut = _value_lut(self.cfg)
        self._footprint = _Footprint(footprint_mask(self.cfg), self._lut, self.cfg)
        self._frames: Deque[np.ndarray] = deque(maxlen=self.cfg.history)
        # The last path seen (its bytes), checked, with its geometry: a plan stays the same for
        # many control periods, so it is validated and measured once.
        self._path_key: Optional[Tuple[Tuple[int, ...], bytes]] = None
        self._path: Optional[np.ndarray] = None
        self._path_geometry: Optional[_PathGeometry] = None
        # Time since progress: the least path still to go since reset, and builds since the
        # path to go last fell progress_step below it.
        self._least_remaining = math.inf
        self._since_progress = 0

    def reset(self) -> None:
        """Forget the history (call at the start of each episode or goal)."""
        self._frames.clear()
        self._least_remaining = math.inf
        self._since_progress = 0

    @property
    def periods_since_progress(self) -> int:
        """Builds since the path still to go last fell (counted with any ``progress_horizon``)."""
        return self._since_progress

    @property
    def frames_seen(self) -> int:
        """Frames in the history (0 after reset, at most ``history``)."""
        return len(self._frames)

    def build(
        self,
        grid: np.ndarray,
        resolution: float,
        origin_xy: Sequence[float],
        robot_pose: Sequence[float],
        path: np.ndarray,
        velocity: Sequence[float],
    ) -> Observation:
        """Append the current frame and return the stacked observation.

        ``robot_pose`` (x, y, yaw) and ``path`` (N, 2) are in the grid's frame; ``velocity`` is
        (v, w) of the robot (odometry twist), m/s and rad/s.
        """
        arr = _check_grid(grid)
        res = _finite(resolution, "resolution")
        if res <= 0.0:
            raise ObservationError(f"resolution must be > 0, got {res}")
        origin = _finite_vector(origin_xy, 2, "origin")
        pose = _finite_vector(robot_pose, 3, "robot_pose")
        vel = _finite_vector(velocity, 2, "velocity")
        waypoints, geometry = self._checked_path(path)

        frame = _egocentric(arr, res, origin, pose, self.cfg, self._lut, self._footprint)
        sight = _LineOfSight(arr, res, origin) if self.cfg.visible_local_goal else None
        gx, gy, remaining = _local_goal(waypoints, pose, self.cfg.lookahead, geometry, sight)
        if remaining <= self._least_remaining - self.cfg.progress_step:
            self._least_remaining = remaining
            self._since_progress = 0
        else:
            self._since_progress += 1
        if not self._frames:
            for _ in range(self.cfg.history):
                self._frames.append(frame)
        else:
            self._frames.append(frame)
        maps = np.empty((len(self._frames), *frame.shape), dtype=frame.dtype)
        for i, past in enumerate(self._frames):
            maps[i] = past
        values = [gx, gy, vel[0], vel[1]]
        if self.cfg.progress_horizon > 0:
            values.append(
                min(self._since_progress, self.cfg.progress_horizon) / self.cfg.progress_horizon
            )
        vector = np.array(values, dtype=np.float32)
        return Observation(maps=maps, vector=vector)

    def _checked_path(self, path: Any) -> Tuple[np.ndarray, Optional[_PathGeometry]]:
        """``_check_path(path)`` and its geometry, reused while the path's contents repeat."""
        try:
            raw = np.asarray(path, dtype=np.float64)
        except (TypeError, ValueError):
            raise ObservationError("path must be an (N, 2) array of positions") from None
        key = (raw.shape, raw.tobytes())
        if key != self._path_key:
            # A copy: the caller may change its array in place later.
            waypoints = np.array(_check_path(raw))
            geometry = _PathGeometry(waypoints) if waypoints.shape[0] > 1 else None
            self._path_key, self._path, self._path_geometry = key, waypoints, geometry
        return self._path, self._path_geometry


def observation_to_image(obs: Observation) -> np.ndarray:
    """uint8 (size, size * history): the maps side by side, oldest left, 0 = free, 255 = lethal.

    For the planner's ``~observation`` topic (``mono8``). Non-finite values show as 0.
    """
    maps = np.nan_to_num(np.asarray(obs.maps, dtype=np.float32), nan=0.0, posinf=1.0, neginf=0.0)
    if maps.ndim != 3:
        raise ObservationError(f"observation maps must be 3-D, got shape {maps.shape}")
    wide = np.concatenate(list(maps), axis=1)
    return np.clip(np.rint(wide * 255.0), 0, 255).astype(np.uint8)
