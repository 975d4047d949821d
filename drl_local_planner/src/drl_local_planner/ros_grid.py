"""ROS message conversions for grids and scans (no node logic here).

* ``grid_from_msg`` / ``apply_update``: read a costmap_2d-style ``nav_msgs/OccupancyGrid`` and
  its ``map_msgs/OccupancyGridUpdate`` patches into a validated numpy ``Grid``; anything
  malformed raises GridError naming what is wrong (RELIABILITY.md: rejected with a reason).
* ``grid_to_msg`` / ``update_to_msg``: the inverse, for the costmap node.
* ``scan_from_msg``: ``sensor_msgs/LaserScan`` -> ``costmap.ScanInput``; a malformed header
  raises ScanError. Non-finite ranges are kept: the costmap applies REP 117 to them.

An update with width or height 0 is valid and patches nothing: the costmap node publishes one
when a cycle changed no cell, so that consumers see from its stamp that the grid is current.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from typing import AbstractSet, Any, Optional, Tuple

import numpy as np
import rospy
from map_msgs.msg import OccupancyGridUpdate
from nav_msgs.msg import OccupancyGrid
from sensor_msgs.msg import LaserScan

from box2d_sim.pose2d import yaw_from_quaternion
from drl_local_planner.costmap import CostmapError, ScanInput

__all__ = [
    "Grid",
    "GridError",
    "ScanError",
    "apply_update",
    "grid_from_msg",
    "grid_to_msg",
    "scan_from_msg",
    "update_to_msg",
]

# A quaternion whose norm is this far from 1 is malformed rather than rounded.
_QUAT_NORM_TOL = 1e-3
# Rotation components this small are taken as no rotation (float32 round trips, etc.).
_ROTATION_TOL = 1e-6


class GridError(ValueError):
    """A malformed OccupancyGrid or OccupancyGridUpdate; the message says what is wrong."""


class ScanError(ValueError):
    """A malformed LaserScan; the message says what is wrong."""


@dataclasses.dataclass(frozen=True)
class Grid:
    """A validated occupancy grid: ``data[my, mx]``, row 0 at the lowest y (OccupancyGrid)."""

    data: np.ndarray
    """int8 values -1..100, shape (height, width)."""
    resolution: float
    """Metres per cell."""
    origin: Tuple[float, float]
    """World (x, y) of the corner of cell (0, 0) in ``frame_id``."""
    frame_id: str
    """Frame of the grid (``header.frame_id``, leading '/' removed)."""
    stamp: float
    """``header.stamp`` in seconds: the time the data describe."""

    @property
    def width(self) -> int:
        return int(self.data.shape[1])

    @property
    def height(self) -> int:
        return int(self.data.shape[0])


def _values(raw: Any, expected: int, what: str) -> np.ndarray:
    """int8 array from an int8[] field (rospy gives a tuple or list; bytes also accepted)."""
    if isinstance(raw, (bytes, bytearray, memoryview)):
        arr = np.frombuffer(raw, dtype=np.int8)
    elif isinstance(raw, tuple) and len(raw) == expected:
        # A deserialized int8[] is a tuple of ints: packing it back to bytes is ~3x faster
        # than np.asarray over the Python ints. Anything struct refuses (a value outside
        # -128..127, a non-integer) takes the general path below for its error message.
        try:
            arr = np.frombuffer(struct.pack(f"{expected}b", *raw), dtype=np.int8)
        except struct.error:
            return _values(list(raw), expected, what)
    else:
        try:
            arr = np.asarray(raw)
        except (TypeError, ValueError) as exc:
            raise GridError(f"{what}: data is not an array of integers ({exc})") from None
        if arr.size == 0:
            arr = arr.astype(np.int8)
    if arr.ndim != 1:
        arr = arr.reshape(-1)
    if arr.size != expected:
        raise GridError(f"{what}: len(data) is {arr.size}, expected {expected}")
    if arr.dtype.kind not in "iu":
        raise GridError(f"{what}: data must be integers, got dtype {arr.dtype}")
    if arr.dtype != np.int8:
        wide = arr.astype(np.int64)
        bad = (wide < -1) | (wide > 100)
        if bad.any():
            raise GridError(f"{what}: value {int(wide[bad][0])} is outside -1..100")
        return wide.astype(np.int8)
    bad = arr < -1
    bad |= arr > 100
    if bad.any():
        raise GridError(f"{what}: value {int(arr[bad][0])} is outside -1..100")
    return arr


def _frame(frame_id: Any, what: str) -> str:
    if not isinstance(frame_id, str) or not frame_id.strip("/ "):
        raise GridError(f"{what}: header.frame_id is empty")
    return frame_id.lstrip("/")


def grid_from_msg(msg: OccupancyGrid, known_frames: Optional[AbstractSet[str]] = None) -> Grid:
    """Validate an OccupancyGrid and return it as a Grid (a copy; the message is not kept).

    Raises GridError for: width or height 0, len(data) != width * height, values outside
    -1..100, resolution <= 0 or non-finite, NaN/Inf origin, an origin rotation that is not the
    identity (non-unit quaternion or non-zero yaw), an empty frame_id, or a frame_id not in
    ``known_frames`` when that is given.
    """
    info = msg.info
    width, height = int(info.width), int(info.height)
    if width <= 0 or height <= 0:
        raise GridError(f"grid: width and height must be > 0, got {width} x {height}")
    resolution = float(info.resolution)
    if not math.isfinite(resolution) or resolution <= 0.0:
        raise GridError(f"grid: resolution must be finite and > 0, got {resolution!r}")
    # The message carries resolution as float32 (0.05 arrives as 0.0500000007...): take the
    # shortest decimal with that float32 value, which is what the publisher configured.
    resolution = float(str(np.float32(resolution)))
    position = info.origin.position
    ox, oy, oz = float(position.x), float(position.y), float(position.z)
    if not (math.isfinite(ox) and math.isfinite(oy) and math.isfinite(oz)):
        raise GridError(f"grid: origin position must be finite, got ({ox}, {oy}, {oz})")
    q = info.origin.orientation
    qx, qy, qz, qw = float(q.x), float(q.y), float(q.z), float(q.w)
    norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if not math.isfinite(norm) or abs(norm - 1.0) > _QUAT_NORM_TOL:
        raise GridError(
            f"grid: origin orientation is not a unit quaternion "
            f"({qx}, {qy}, {qz}, {qw}), norm {norm:.6g}"
        )
    if max(abs(qx), abs(qy), abs(qz)) > _ROTATION_TOL:
        yaw = yaw_from_quaternion(q)
        raise GridError(
            f"grid: origin rotation must be the identity, got yaw {yaw:.6g} rad "
            f"(quaternion ({qx}, {qy}, {qz}, {qw}))"
        )
    frame = _frame(msg.header.frame_id, "grid")
    if known_frames is not None and frame not in known_frames:
        raise GridError(
            f"grid: frame_id {frame!r} is not a known frame ({', '.join(sorted(known_frames))})"
        )
    data = _values(msg.data, width * height, "grid").reshape(height, width).copy()
    return Grid(
        data=data,
        resolution=resolution,
        origin=(ox, oy),
        frame_id=frame,
        stamp=msg.header.stamp.to_sec(),
    )


def apply_update(grid: Grid, update: OccupancyGridUpdate) -> Grid:
    """A new Grid with ``update`` patched in (costmap_2d semantics), stamped with its stamp.

    ``grid[y + j, x + i] = data[j * width + i]``. Raises GridError when the box leaves the grid,
    len(data) != width * height, a value is outside -1..100, or the update's frame_id (when
    set) is not the grid's. A 0-wide or 0-high update only restamps the grid.
    """
    x, y = int(update.x), int(update.y)
    w, h = int(update.width), int(update.height)
    if x < 0 or y < 0 or w < 0 or h < 0:
        raise GridError(f"update: x, y, width, height must be >= 0, got ({x}, {y}, {w}, {h})")
    if x + w > grid.width or y + h > grid.height:
        raise GridError(
            f"update: box x={x} y={y} {w}x{h} leaves the {grid.width}x{grid.height} grid"
        )
    frame = update.header.frame_id
    if isinstance(frame, str) and frame.strip("/ ") and frame.lstrip("/") != grid.frame_id:
        raise GridError(f"update: frame_id {frame!r} is not the grid's {grid.frame_id!r}")
    values = _values(update.data, w * h, "update")
    data = grid.data.copy()
    if w and h:
        data[y : y + h, x : x + w] = values.reshape(h, w)
    return dataclasses.replace(grid, data=data, stamp=update.header.stamp.to_sec())


def grid_to_msg(
    occupancy: np.ndarray,
    resolution: float,
    origin: Tuple[float, float],
    frame_id: str,
    stamp: rospy.Time,
) -> OccupancyGrid:
    """OccupancyGrid from int8 values (height, width), row 0 at the lowest y."""
    grid = np.asarray(occupancy)
    if grid.ndim != 2:
        raise GridError(f"occupancy must be 2-D, got shape {grid.shape}")
    msg = OccupancyGrid()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.info.map_load_time = stamp
    msg.info.resolution = float(resolution)
    msg.info.height, msg.info.width = int(grid.shape[0]), int(grid.shape[1])
    msg.info.origin.position.x = float(origin[0])
    msg.info.origin.position.y = float(origin[1])
    msg.info.origin.orientation.w = 1.0
    msg.data = grid.astype(np.int8, copy=False).ravel().tolist()
    return msg


def update_to_msg(
    occupancy: np.ndarray,
    region: Optional[Tuple[int, int, int, int]],
    frame_id: str,
    stamp: rospy.Time,
) -> OccupancyGridUpdate:
    """OccupancyGridUpdate of ``occupancy[y:y+h, x:x+w]`` for ``region`` (x, y, w, h).

    ``region`` None gives the empty (0 x 0) update, which says "unchanged as of ``stamp``".
    """
    grid = np.asarray(occupancy)
    msg = OccupancyGridUpdate()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    if region is None:
        msg.x = msg.y = msg.width = msg.height = 0
        msg.data = []
        return msg
    x, y, w, h = (int(v) for v in region)
    if x < 0 or y < 0 or w < 0 or h < 0 or y + h > grid.shape[0] or x + w > grid.shape[1]:
        raise GridError(f"region {region} leaves the {grid.shape[1]}x{grid.shape[0]} grid")
    msg.x, msg.y, msg.width, msg.height = x, y, w, h
    msg.data = grid[y : y + h, x : x + w].astype(np.int8, copy=False).ravel().tolist()
    return msg


def scan_from_msg(msg: LaserScan) -> ScanInput:
    """LaserScan -> ScanInput, or ScanError naming what is malformed.

    Refused: non-finite angle_min / angle_max / angle_increment, angle_increment 0, no ranges,
    more than a full turn of beams, a beam count that disagrees with angle_min..angle_max by
    more than one beam (some drivers are off by one), intensities present with another length,
    range_min < 0 or non-finite, range_max <= range_min or non-finite. NaN and +-Inf ranges are
    kept (REP 117, applied by the costmap).
    """
    angle_min, angle_max = float(msg.angle_min), float(msg.angle_max)
    increment = float(msg.angle_increment)
    for name, value in (
        ("angle_min", angle_min),
        ("angle_max", angle_max),
        ("angle_increment", increment),
    ):
        if not math.isfinite(value):
            raise ScanError(f"scan: {name} must be finite, got {value!r}")
    if increment == 0.0:
        raise ScanError("scan: angle_increment is 0")
    range_min, range_max = float(msg.range_min), float(msg.range_max)
    if not math.isfinite(range_min) or range_min < 0.0:
        raise ScanError(f"scan: range_min must be finite and >= 0, got {range_min!r}")
    if not math.isfinite(range_max) or range_max <= range_min:
        raise ScanError(
            f"scan: range_max must be finite and > range_min ({range_min}), got {range_max!r}"
        )
    raw = msg.ranges
    if isinstance(raw, (bytes, bytearray, memoryview)):
        ranges = np.frombuffer(raw, dtype=np.float32)
    else:
        try:
            ranges = np.asarray(raw, dtype=np.float32).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise ScanError(f"scan: ranges are not numbers ({exc})") from None
    n = ranges.size
    if n == 0:
        raise ScanError("scan: ranges is empty")
    expected = (angle_max - angle_min) / increment + 1.0
    if abs(expected - n) > 1.0 + 1e-3:
        raise ScanError(
            f"scan: {n} ranges, but angle_min {angle_min:.6g} .. angle_max {angle_max:.6g} "
            f"in steps of {increment:.6g} gives {expected:.1f}"
        )
    if (n - 1) * abs(increment) > 2.0 * math.pi + abs(increment):
        raise ScanError(f"scan: {n} beams of {increment:.6g} rad cover more than a full turn")
    intensities = msg.intensities
    if len(intensities) not in (0, n):
        raise ScanError(f"scan: {len(intensities)} intensities for {n} ranges")
    try:
        return ScanInput(
            angle_min=angle_min,
            angle_increment=increment,
            range_min=range_min,
            range_max=range_max,
            ranges=ranges,
        )
    except CostmapError as exc:
        raise ScanError(f"scan: {exc}") from None
