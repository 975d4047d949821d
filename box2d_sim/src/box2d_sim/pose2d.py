"""Planar poses (x, y, yaw): angle wrapping, SE(2) compose/invert, yaw <-> quaternion.

The one copy of this math for the simulator, the planner, training and bag evaluation.
Pure: no rospy. Messages are read duck-typed (anything with ``.x .y .z .w``, ``.position`` /
``.orientation`` or ``.translation`` / ``.rotation``), so rosbags' and rospy's messages and
test doubles all work. Lives in box2d_sim because drl_local_planner depends on box2d_sim,
not the other way round.

A pose ``a = (x, y, yaw)`` is also the transform from its own frame to its parent's:
``compose(a, b)`` is "b, given in a's frame, expressed in a's parent", and
``compose(invert(a), a)`` is the identity. Every returned yaw is in (-pi, pi].
"""

from __future__ import annotations

import math
from typing import Any, Tuple, Union

import numpy as np

__all__ = [
    "compose",
    "invert",
    "pose2d_from_pose",
    "pose2d_from_transform",
    "quaternion_from_yaw",
    "transform_points",
    "wrap_angle",
    "yaw_from_quaternion",
]

ArrayLike = Union[float, np.ndarray, Any]

_TWO_PI = 2.0 * math.pi


def wrap_angle(angle: ArrayLike) -> Any:
    """`angle` in (-pi, pi] (a float for a scalar, an array for an array).

    Angles already in range come back bit for bit; others are shifted by whole turns.
    """
    a = np.asarray(angle, dtype=np.float64)
    shifted = math.pi - np.mod(math.pi - a, _TWO_PI)
    # np.mod may round a tiny negative argument up to exactly 2 pi, which gives -pi.
    shifted = np.where(shifted <= -math.pi, shifted + _TWO_PI, shifted)
    wrapped = np.where((a > -math.pi) & (a <= math.pi), a, shifted)
    return float(wrapped) if wrapped.ndim == 0 else wrapped


def compose(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """``a * b`` for poses (..., 3): b, given in a's frame, expressed in a's parent frame.

    Broadcasts: one pose with one pose gives (3,), one with (N, 3) or (N, 3) with (N, 3)
    gives (N, 3).
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack(np.broadcast_arrays(x, y, wrap_angle(a[..., 2] + b[..., 2])), axis=-1)


def invert(a: ArrayLike) -> np.ndarray:
    """The inverse transform of poses (..., 3): ``compose(invert(a), a)`` is the identity."""
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = -c * a[..., 0] - s * a[..., 1]
    y = s * a[..., 0] - c * a[..., 1]
    return np.stack(np.broadcast_arrays(x, y, wrap_angle(-a[..., 2])), axis=-1)


def transform_points(points: ArrayLike, transform: ArrayLike) -> np.ndarray:
    """Points (N, 2) given in a frame -> the same points in its parent, for the frame's pose
    `transform` (tx, ty, yaw): ``p' = R(yaw) p + t``."""
    tx, ty, yaw = (float(v) for v in transform)
    c, s = math.cos(yaw), math.sin(yaw)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    return np.column_stack([tx + c * pts[:, 0] - s * pts[:, 1], ty + s * pts[:, 0] + c * pts[:, 1]])


def yaw_from_quaternion(q: Any) -> float:
    """Rotation about z of a quaternion (``.x .y .z .w``), as REP 103 robots use it."""
    x, y, z, w = float(q.x), float(q.y), float(q.z), float(q.w)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    # atan2 gives -pi for a -0.0 numerator: the same angle, outside (-pi, pi].
    return math.pi if yaw == -math.pi else yaw


def quaternion_from_yaw(yaw: float) -> Tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by `yaw` about z; ``Quaternion(*quaternion_from_yaw(a))``."""
    half = 0.5 * float(yaw)
    return 0.0, 0.0, math.sin(half), math.cos(half)


def pose2d_from_pose(pose: Any) -> Tuple[float, float, float]:
    """(x, y, yaw) of a geometry_msgs/Pose (``.position``, ``.orientation``)."""
    p = pose.position
    return float(p.x), float(p.y), yaw_from_quaternion(pose.orientation)


def pose2d_from_transform(transform: Any) -> Tuple[float, float, float]:
    """(x, y, yaw) of a geometry_msgs/Transform (``.translation``, ``.rotation``)."""
    t = transform.translation
    return float(t.x), float(t.y), yaw_from_quaternion(transform.rotation)
