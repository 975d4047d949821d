"""Vectorised ray casting: all beams against all segments and all circles at once.

Pure numpy, no Box2D: the lidar plugin feeds it the world's geometry, tests feed it
hand-made geometry. Semantics follow Box2D's own ray casts so the two agree:
a ray starting inside a circle or a closed polygon does not see that shape, which for
polygons falls out of back-face culling (only edges whose outward normal faces the
origin can be the first thing a ray from outside hits).
"""

from __future__ import annotations

from typing import Tuple

import numpy as np

__all__ = [
    "as_float32",
    "beam_angles",
    "circles_ahead",
    "front_facing",
    "ray_circle_ranges",
    "ray_segment_ranges",
    "scan_geometry",
    "segments_ahead",
]

# Metres behind the laser a shape must lie, all of it, to be skipped by a scan whose beams
# never point backwards. Float error of a ray-shape intersection is ~1e-15 m at these scales,
# so a shape this far behind can never produce a (spurious) hit: skipping it changes no range.
_BEHIND_MARGIN = 1e-3


def as_float32(value: float) -> float:
    """`value` as sensor_msgs/LaserScan carries it (float32), back as a Python float."""
    return float(np.float32(value))


def scan_geometry(fov: float, beams: int) -> Tuple[float, float]:
    """(angle_min, angle_increment) of a scan: first beam at -fov/2, last at +fov/2.

    Both are rounded to float32, the precision of a LaserScan message, and the beams are cast
    along exactly these angles: whoever rebuilds the rays from the message (costmap_node, the
    in-process env, a bag replay) gets the sim's rays to the bit. With the float64 angles, a
    beam along a cell edge (a laser on the lattice, a wall below it) fell on either side of
    that edge depending on the transport.
    """
    if beams < 2:
        raise ValueError("a scan needs at least 2 beams")
    return as_float32(-0.5 * fov), as_float32(fov / (beams - 1))


def beam_angles(fov: float, beams: int) -> np.ndarray:
    """LaserScan angles ``angle_min + i * angle_increment`` (angle_max inclusive)."""
    angle_min, increment = scan_geometry(fov, beams)
    return angle_min + increment * np.arange(beams, dtype=np.float64)


def front_facing(
    origin: Tuple[float, float], starts: np.ndarray, normals: np.ndarray
) -> np.ndarray:
    """Mask of edges whose outward normal faces `origin` (the only ones a ray can enter)."""
    rel_x = origin[0] - starts[:, 0]
    rel_y = origin[1] - starts[:, 1]
    return rel_x * normals[:, 0] + rel_y * normals[:, 1] > 0.0


def segments_ahead(
    origin: Tuple[float, float], axis: Tuple[float, float], starts: np.ndarray, edges: np.ndarray
) -> np.ndarray:
    """Mask of segments not wholly behind the line through `origin` normal to unit `axis`.

    For a scan of at most 180 degrees centred on `axis` the others cannot be hit.
    """
    rel_x = starts[:, 0] - origin[0]
    rel_y = starts[:, 1] - origin[1]
    ahead_start = rel_x * axis[0] + rel_y * axis[1]
    ahead_end = ahead_start + edges[:, 0] * axis[0] + edges[:, 1] * axis[1]
    return np.maximum(ahead_start, ahead_end) >= -_BEHIND_MARGIN


def circles_ahead(
    origin: Tuple[float, float], axis: Tuple[float, float], circles: np.ndarray
) -> np.ndarray:
    """Mask of circles (x, y, r rows) not wholly behind the line through `origin` normal to
    unit `axis` (see `segments_ahead`)."""
    ahead = (circles[:, 0] - origin[0]) * axis[0] + (circles[:, 1] - origin[1]) * axis[1]
    return ahead + circles[:, 2] >= -_BEHIND_MARGIN


def ray_segment_ranges(
    origin: Tuple[float, float],
    cos_a: np.ndarray,
    sin_a: np.ndarray,
    starts: np.ndarray,
    edges: np.ndarray,
    range_max: float,
) -> np.ndarray:
    """Distance along each unit ray to the nearest segment, +inf when none within range_max.

    Segments are `starts[k] + s * edges[k]` for s in [0, 1]. Solving
    o + t d = p + s e with 2-D cross products gives t = (a x e) / (d x e) and
    s = (a x d) / (d x e), where a = p - o; parallel rays (d x e = 0) never hit.
    """
    n_beams = cos_a.shape[0]
    if starts.shape[0] == 0:
        return np.full(n_beams, np.inf)
    ax = starts[:, 0] - origin[0]
    ay = starts[:, 1] - origin[1]
    ex = edges[:, 0]
    ey = edges[:, 1]
    # (S, B) arrays, one row per segment: the nearest hit is then an elementwise minimum
    # over rows, much faster than a reduction along short rows of a (B, S) array.
    denom = np.multiply.outer(ey, cos_a)
    denom -= np.multiply.outer(ex, sin_a)
    num_s = np.multiply.outer(ax, sin_a)
    num_s -= np.multiply.outer(ay, cos_a)
    num_t = (ax * ey - ay * ex)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.divide(1.0, denom, out=denom)
        t = num_t * inv
        s = np.multiply(num_s, inv, out=num_s)
    # t <= range_max is checked on the per-beam minimum: the nearest hit with t >= 0 is
    # within range exactly when some hit is.
    hit = t >= 0.0  # False for NaN (0 / 0 of a ray along its segment's line)
    hit &= s >= 0.0
    hit &= s <= 1.0
    ranges = np.where(hit, t, np.inf).min(axis=0)
    ranges[ranges > range_max] = np.inf
    return ranges


def ray_circle_ranges(
    origin: Tuple[float, float],
    cos_a: np.ndarray,
    sin_a: np.ndarray,
    centers: np.ndarray,
    radii: np.ndarray,
    range_max: float,
) -> np.ndarray:
    """Distance along each unit ray to the nearest circle, +inf when none within range_max.

    With f = o - c and b = f . d the entry point is t = -b - sqrt(b^2 - (|f|^2 - r^2)).
    Circles that contain the origin give t < 0 and are ignored, as Box2D does.
    """
    n_beams = cos_a.shape[0]
    if centers.shape[0] == 0:
        return np.full(n_beams, np.inf)
    fx = origin[0] - centers[:, 0]
    fy = origin[1] - centers[:, 1]
    c = (fx * fx + fy * fy - radii * radii)[:, None]
    # (C, B) arrays, one row per circle (see ray_segment_ranges).
    b = np.multiply.outer(fx, cos_a)
    b += np.multiply.outer(fy, sin_a)
    disc = b * b
    disc -= c
    miss = disc < 0.0
    with np.errstate(invalid="ignore"):
        t = np.sqrt(disc, out=disc)
    np.negative(b, out=b)
    t = np.subtract(b, t, out=t)
    miss |= t < 0.0
    t[miss] = np.inf
    ranges = t.min(axis=0)
    ranges[ranges > range_max] = np.inf
    return ranges
