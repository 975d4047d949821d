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

__all__ = ["beam_angles", "front_facing", "ray_circle_ranges", "ray_segment_ranges"]


def beam_angles(fov: float, beams: int) -> np.ndarray:
    """LaserScan angles: first beam at -fov/2, last at +fov/2 (angle_max inclusive)."""
    if beams < 2:
        raise ValueError("a scan needs at least 2 beams")
    increment = fov / (beams - 1)
    return -0.5 * fov + increment * np.arange(beams, dtype=np.float64)


def front_facing(
    origin: Tuple[float, float], starts: np.ndarray, normals: np.ndarray
) -> np.ndarray:
    """Mask of edges whose outward normal faces `origin` (the only ones a ray can enter)."""
    rel_x = origin[0] - starts[:, 0]
    rel_y = origin[1] - starts[:, 1]
    return rel_x * normals[:, 0] + rel_y * normals[:, 1] > 0.0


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
    # (B, S) denominators; the numerator of t depends on the segment only.
    denom = np.multiply.outer(cos_a, ey)
    denom -= np.multiply.outer(sin_a, ex)
    num_s = np.multiply.outer(sin_a, ax)
    num_s -= np.multiply.outer(cos_a, ay)
    num_t = ax * ey - ay * ex
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / denom
        t = num_t * inv
        s = num_s * inv
    valid = (t >= 0.0) & (t <= range_max) & (s >= 0.0) & (s <= 1.0)
    t[~valid] = np.inf
    return t.min(axis=1)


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
    c = fx * fx + fy * fy - radii * radii
    b = np.multiply.outer(cos_a, fx)
    b += np.multiply.outer(sin_a, fy)
    disc = b * b - c
    with np.errstate(invalid="ignore"):
        t = -b - np.sqrt(disc)
    valid = (disc >= 0.0) & (t >= 0.0) & (t <= range_max)
    t[~valid] = np.inf
    return t.min(axis=1)
