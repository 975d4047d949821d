"""Conversions from the simulator core's plain data to ROS 1 messages (no node logic here).

Kept apart from the node so tests and the training bridge can build the same messages.
"""

from __future__ import annotations

from typing import Iterable, List, Sequence, Tuple

import numpy as np
import rospy
from geometry_msgs.msg import Point, Pose2D, Quaternion, TransformStamped
from nav_msgs.msg import OccupancyGrid, Odometry
from sensor_msgs.msg import LaserScan
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker

from box2d_sim.pose2d import quaternion_from_yaw


def yaw_to_quaternion(yaw: float) -> Quaternion:
    return Quaternion(*quaternion_from_yaw(yaw))


def to_ros_time(seconds: float) -> rospy.Time:
    # Sim time is exact in whole nanoseconds: go through an integer to avoid float rounding.
    return rospy.Time(nsecs=round(seconds * 1e9))


def pose2d(pose: Sequence[float]) -> Pose2D:
    return Pose2D(x=float(pose[0]), y=float(pose[1]), theta=float(pose[2]))


def laser_scan(reading, stamp: rospy.Time, frame_id: str, scan_time: float) -> LaserScan:
    msg = LaserScan()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    beams = len(reading.ranges)
    msg.angle_min = float(reading.angle_min)
    msg.angle_increment = float(reading.angle_increment)
    msg.angle_max = float(reading.angle_min + (beams - 1) * reading.angle_increment)
    msg.time_increment = 0.0  # all beams of a simulated scan are taken at one instant
    msg.scan_time = float(scan_time)
    msg.range_min = float(reading.range_min)
    msg.range_max = float(reading.range_max)
    msg.ranges = np.asarray(reading.ranges, dtype=np.float32).tolist()
    return msg


def odometry(
    pose: Sequence[float],
    twist: Sequence[float],
    stamp: rospy.Time,
    frame_id: str,
    child_frame_id: str,
) -> Odometry:
    """REP 105 odometry: pose in `frame_id`, twist (v, w) in the body frame `child_frame_id`."""
    msg = Odometry()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    msg.pose.pose.position.x = float(pose[0])
    msg.pose.pose.position.y = float(pose[1])
    msg.pose.pose.orientation = yaw_to_quaternion(float(pose[2]))
    msg.twist.twist.linear.x = float(twist[0])
    msg.twist.twist.angular.z = float(twist[1])
    # Ground truth: tiny, non-zero covariances so filters that invert them do not blow up.
    for index in (0, 7, 14, 21, 28, 35):
        msg.pose.covariance[index] = 1e-6
        msg.twist.covariance[index] = 1e-6
    return msg


def transform(
    parent: str, child: str, pose: Sequence[float], stamp: rospy.Time
) -> TransformStamped:
    msg = TransformStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = parent
    msg.child_frame_id = child
    msg.transform.translation.x = float(pose[0])
    msg.transform.translation.y = float(pose[1])
    msg.transform.rotation = yaw_to_quaternion(float(pose[2]))
    return msg


def occupancy_grid(
    grid: np.ndarray,
    resolution: float,
    origin: Tuple[float, float],
    frame_id: str,
    stamp: rospy.Time,
) -> OccupancyGrid:
    """`grid` is int8-compatible (0 free, 100 occupied, -1 unknown), row 0 = lowest y."""
    msg = OccupancyGrid()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.info.map_load_time = stamp
    msg.info.resolution = float(resolution)
    msg.info.height, msg.info.width = int(grid.shape[0]), int(grid.shape[1])
    msg.info.origin.position.x = float(origin[0])
    msg.info.origin.position.y = float(origin[1])
    msg.info.origin.orientation.w = 1.0
    msg.data = np.asarray(grid, dtype=np.int8).ravel().tolist()
    return msg


def color(r: float, g: float, b: float, a: float = 1.0) -> ColorRGBA:
    return ColorRGBA(r=r, g=g, b=b, a=a)


def _marker(
    kind: int, marker_id: int, namespace: str, frame_id: str, stamp: rospy.Time, rgba: ColorRGBA
) -> Marker:
    marker = Marker(type=kind, action=Marker.ADD, ns=namespace, id=marker_id, color=rgba)
    marker.header.frame_id = frame_id
    marker.header.stamp = stamp
    marker.pose.orientation.w = 1.0
    return marker


def polygon_marker(
    marker_id: int,
    namespace: str,
    points: Iterable[Sequence[float]],
    frame_id: str,
    stamp: rospy.Time,
    rgba: ColorRGBA,
    width: float = 0.03,
) -> Marker:
    """A closed LINE_STRIP through `points` (world coordinates)."""
    marker = _marker(Marker.LINE_STRIP, marker_id, namespace, frame_id, stamp, rgba)
    marker.scale.x = width
    vertices: List[Point] = [Point(x=float(p[0]), y=float(p[1]), z=0.0) for p in points]
    if vertices:
        vertices.append(vertices[0])
    marker.points = vertices
    return marker


def disc_marker(
    marker_id: int,
    namespace: str,
    center: Sequence[float],
    radius: float,
    frame_id: str,
    stamp: rospy.Time,
    rgba: ColorRGBA,
    height: float = 0.5,
) -> Marker:
    """A CYLINDER standing on the ground at `center`."""
    marker = _marker(Marker.CYLINDER, marker_id, namespace, frame_id, stamp, rgba)
    marker.pose.position.x = float(center[0])
    marker.pose.position.y = float(center[1])
    marker.pose.position.z = height / 2.0
    marker.scale.x = marker.scale.y = 2.0 * float(radius)
    marker.scale.z = height
    return marker
