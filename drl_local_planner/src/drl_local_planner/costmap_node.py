"""`rosrun drl_local_planner costmap_node`: a costmap_2d-like rolling-window local costmap.

A thin adapter around ``drl_local_planner.costmap.LocalCostmap`` (obstacle layer with ray
clearing + inflation layer, costmap_2d's formula and value table). The node does message
conversion, tf and publishing only.

Update policy (event-driven, so the lock-step training bridge sees one costmap per step):

* Every scan on a ``~sensors`` topic triggers one update cycle, timed by the scan's stamp:
  tf ``global_frame <- scan frame`` and ``global_frame <- robot_base_frame`` at that stamp,
  ``update_origin`` at the robot, then, as costmap_2d's obstacle layer does with its
  observation buffers, the latest scan of *every* sensor heard within ``~sensor_timeout`` of
  that stamp is cleared and marked (each at the sensor pose it was taken from), and the
  inflation layer runs. So several sensors fuse into one grid, and the result does not depend
  on which sensor's scan came last (a cell marked by one sensor in a cycle is not cleared by
  another's ray). A sensor silent for longer than ``~sensor_timeout`` is left out of the
  cycle with a throttled warning; its old marks stay until rays clear them.
* tf is waited for (at most 0.2 s) in *wall* time (sim time may be frozen in lock-step); if
  the transform at the stamp is not there by then, the newest one is used, with a throttled
  warning, when it is at most ``~transform_tolerance`` away from the stamp, else the scan is
  skipped with a throttled warning.
* ``~publish_frequency`` 0 (default): publish after each cycle. > 0: publish at that rate
  (ROS time), each time what changed since the last publish.
* Publishing: ``move_base/local_costmap/costmap`` (full OccupancyGrid) on the first publish
  and whenever the origin or size changed (rolling window: the robot crossed a cell), and to
  each new subscriber on connect (like costmap_2d); otherwise
  ``move_base/local_costmap/costmap_updates`` with the bounding box of the changed cells,
  or an empty (0 x 0) update when nothing changed, so consumers can tell from its stamp that
  the grid is current (a standing robot in a static scene must not look like stale data).
* ``header.stamp`` of grids and updates is the stamp of the scan that triggered the cycle:
  consumers measure data age with it.
* A time jump back (ROS time going backwards, or a sensor's stamps going back by more than
  ``~sensor_timeout``: a simulator restart, a looping bag) clears the costmap and the tf
  buffer. A scan stamped a little before the last one of its sensor (out of order) is dropped
  and counted; it never wipes the grid.
* ``move_base/local_costmap/footprint`` (PolygonStamped in ``robot_base_frame``), latched.
* A robot's costmap_2d YAML (``~costmap_yaml``, or loaded with rosparam under
  ``~local_costmap/`` or straight into ``~``) maps onto these parameters
  (``costmap2d_params``): known keys map, the others are named in a warning.
* dynamic_reconfigure (``cfg/Costmap.cfg``): size, resolution, footprint, inflation, ranges,
  tf tolerance, sensor timeout, each change checked as at start; a new size or resolution
  starts the grid afresh, the other changes keep the obstacles seen so far.

Malformed scans (see ``ros_grid.scan_from_msg``) are rejected with a throttled warning; no
exception escapes a callback.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import sys
import threading
import time
from typing import Any, Dict, List, Mapping, Optional, Tuple

import numpy as np
import rospy
import tf2_ros
from geometry_msgs.msg import Point32, PolygonStamped, TransformStamped
from map_msgs.msg import OccupancyGridUpdate
from nav_msgs.msg import OccupancyGrid
from sensor_msgs.msg import LaserScan
from std_srvs.srv import Empty, EmptyResponse

from box2d_sim.config import ConfigError, load_dataclass
from box2d_sim.master_watch import exit_when_master_lost
from box2d_sim.pose2d import pose2d_from_transform
from drl_local_planner.cfg import CostmapConfig as CostmapReconfigure
from drl_local_planner.costmap import (
    CostmapConfig,
    CostmapError,
    LocalCostmap,
    ScanInput,
    grid_update_region,
)
from drl_local_planner.costmap2d_params import node_params, parse_footprint
from drl_local_planner.reconfigure_server import ReconfigureServer, log_changes
from drl_local_planner.ros_grid import ScanError, grid_to_msg, scan_from_msg, update_to_msg
from drl_local_planner.ros_time import StaticKeepingBuffer

__all__ = [
    "RECONFIGURABLE",
    "CostmapNode",
    "CostmapNodeParams",
    "main",
    "params_from",
    "reconfigurable_values",
    "reconfigure_params",
]

# How long (wall seconds) a scan callback waits for tf at the scan's stamp before falling back
# to the newest transform. The transform is normally there already or follows within a few ms
# (it comes over another connection, handled by another thread); 0.05 s was too short on a
# loaded 2-core machine, where the lock-step bridge's first reset scan was then skipped (no
# older transform to fall back on) and a later one silently used the previous step's pose.
# costmap_2d's tf message filter waits as long as its queue allows; this bound keeps a robot
# whose tf has stopped from holding every scan for long.
_TF_WAIT_S = 0.2
_WARN_PERIOD_S = 2.0
_FOOTPRINT_CIRCLE_POINTS = 16


@dataclasses.dataclass
class CostmapNodeParams:
    """Private parameters of costmap_node (costmap_2d names; unknown keys are errors)."""

    sensors: List[str] = dataclasses.field(default_factory=lambda: ["scan"])
    """LaserScan topics; all of them update the one grid."""
    global_frame: str = "odom"
    """Frame the rolling window lives in (published ``header.frame_id``)."""
    robot_base_frame: str = "base_link"
    """The window is centred on this frame's origin."""
    width: float = 6.0
    """Window width [m], a whole number of cells."""
    height: float = 6.0
    """Window height [m], a whole number of cells."""
    resolution: float = 0.1
    """Cell size [m]."""
    robot_radius: float = 0.2
    """Circular footprint radius [m], used when ``footprint`` is not set."""
    footprint: Optional[List[List[float]]] = None
    """Polygon ``[[x, y], ...]`` in the base frame; overrides ``robot_radius``."""
    inflation_radius: float = 0.55
    """Inflation layer radius [m]."""
    cost_scaling_factor: float = 10.0
    """Decay rate of inflated costs beyond the inscribed radius [1/m]."""
    obstacle_range: float = 2.5
    """Returns closer than this mark obstacles [m]."""
    raytrace_range: float = 3.0
    """Rays clear free space up to this distance [m]."""
    track_unknown_space: bool = False
    """Unseen cells are unknown (-1) instead of free (0)."""
    transform_tolerance: float = 0.3
    """Largest accepted gap between a scan's stamp and the transform used for it [s]."""
    publish_frequency: float = 0.0
    """0: publish after every update; > 0: publish at this rate (ROS time) [Hz]."""
    sensor_timeout: float = 1.0
    """A sensor not heard from for this long is left out of updates, with a warning [s]."""

    def __post_init__(self) -> None:
        if not self.sensors:
            raise ConfigError("~sensors: needs at least one LaserScan topic")
        for i, topic in enumerate(self.sensors):
            if not topic.strip():
                raise ConfigError(f"~sensors[{i}]: empty topic name")
        if len(set(self.sensors)) != len(self.sensors):
            raise ConfigError(f"~sensors: topics repeat: {self.sensors}")
        for name in ("global_frame", "robot_base_frame"):
            if not getattr(self, name).strip("/ "):
                raise ConfigError(f"~{name}: empty frame name")
        for name, allow_zero in (
            ("transform_tolerance", True),
            ("publish_frequency", True),
            ("sensor_timeout", False),
        ):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0.0 or (value == 0.0 and not allow_zero):
                bound = ">= 0" if allow_zero else "> 0"
                raise ConfigError(f"~{name}: must be finite and {bound}, got {value!r}")
        self.costmap_config()  # validates the costmap's own fields

    def costmap_config(self) -> CostmapConfig:
        try:
            return CostmapConfig(
                width_m=self.width,
                height_m=self.height,
                resolution=self.resolution,
                global_frame=self.global_frame.lstrip("/"),
                robot_radius=self.robot_radius,
                footprint=[tuple(p) for p in self.footprint] if self.footprint else None,
                inflation_radius=self.inflation_radius,
                cost_scaling_factor=self.cost_scaling_factor,
                obstacle_range=self.obstacle_range,
                raytrace_range=self.raytrace_range,
                track_unknown_space=self.track_unknown_space,
            )
        except CostmapError as exc:
            text = str(exc).replace("width_m", "width").replace("height_m", "height")
            raise ConfigError(f"~{text}") from None


RECONFIGURABLE = (
    "width",
    "height",
    "resolution",
    "robot_radius",
    "footprint",
    "inflation_radius",
    "cost_scaling_factor",
    "obstacle_range",
    "raytrace_range",
    "transform_tolerance",
    "sensor_timeout",
)
"""What dynamic_reconfigure may change while the node runs (``cfg/Costmap.cfg``); the
sensors, frames, ``publish_frequency`` and ``track_unknown_space`` are read once at start."""


def params_from(private: Mapping[str, Any]) -> Tuple[CostmapNodeParams, List[str]]:
    """The node's parameters from its private namespace (``~costmap_yaml`` files,
    ``~local_costmap/``, its own names; see ``costmap2d_params.node_params``) and the
    warnings to log. ConfigError names the key, and the file it is in."""

    def check(values: Dict[str, Any], where: str) -> None:
        try:
            load_dataclass(CostmapNodeParams, values, where="~")
        except ConfigError as err:
            text = str(err)
            raise ConfigError(where + (text[1:] if text.startswith("~") else text)) from None

    values, warnings = node_params(private, check=check)
    return load_dataclass(CostmapNodeParams, values, where="~"), warnings


def reconfigurable_values(params: CostmapNodeParams) -> Dict[str, Any]:
    """The reconfigurable parameters as dynamic_reconfigure carries them (the footprint as
    costmap_2d's string, empty for a round robot)."""
    values = {name: getattr(params, name) for name in RECONFIGURABLE}
    values["footprint"] = str(params.footprint) if params.footprint else ""
    return values


def reconfigure_params(
    params: CostmapNodeParams, changes: Mapping[str, Any]
) -> Tuple[CostmapNodeParams, Dict[str, str]]:
    """`params` with `changes` applied one by one, each checked as at start: (new parameters,
    name -> why for each refused change, which keeps its old value)."""
    refused: Dict[str, str] = {}
    current = params
    for name, value in changes.items():
        if name not in RECONFIGURABLE:
            refused[name] = f"~{name}: read once at start, not reconfigurable"
            continue
        try:
            if name == "footprint":
                value = parse_footprint(value, "~footprint")
            if value == getattr(current, name):
                continue
            values = dataclasses.asdict(current)
            values[name] = value
            current = load_dataclass(CostmapNodeParams, values, where="~")
        except ConfigError as err:
            refused[name] = str(err)
    return current, refused


class TransformError(Exception):
    """No usable transform for a scan (missing, or further than transform_tolerance)."""


@dataclasses.dataclass
class _Sensor:
    topic: str
    scan: Optional[ScanInput] = None
    pose: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    stamp: Optional[float] = None


def _pose2d(transform: TransformStamped) -> Tuple[float, float, float]:
    return pose2d_from_transform(transform.transform)


def footprint_polygon(config: CostmapConfig) -> List[Tuple[float, float]]:
    """The footprint as a polygon in the base frame (a 16-gon for robot_radius, as costmap_2d)."""
    if config.footprint is not None:
        return list(config.footprint)
    r = config.robot_radius
    n = _FOOTPRINT_CIRCLE_POINTS
    return [
        (r * math.cos(2 * math.pi * i / n), r * math.sin(2 * math.pi * i / n)) for i in range(n)
    ]


class _SendGridOnConnect(rospy.SubscribeListener):
    """costmap_2d's onNewSubscription: a new subscriber gets the current full grid at once."""

    def __init__(self, node: CostmapNode) -> None:
        super().__init__()
        self._node = node

    def peer_subscribe(self, topic_name, topic_publish, peer_publish) -> None:
        msg = self._node.current_grid_msg()
        if msg is not None:
            peer_publish(msg)


class CostmapNode:
    def __init__(self, params: CostmapNodeParams) -> None:
        self.params = params
        self.config = params.costmap_config()
        self.costmap = LocalCostmap(self.config)
        self.global_frame = self.config.global_frame
        self.base_frame = params.robot_base_frame.lstrip("/")
        self._lock = threading.RLock()
        self._throttle: Dict[str, float] = {}
        self._sensors = [_Sensor(topic) for topic in params.sensors]
        self._first_stamp: Optional[float] = None
        # What consumers hold: the last published values, origin and stamp.
        self._published: Optional[np.ndarray] = None
        self._published_origin: Optional[Tuple[float, float]] = None
        self._published_stamp = rospy.Time(0)
        self._pending_stamp: Optional[rospy.Time] = None
        self._last_now: Optional[float] = None
        # Scans dropped per topic (out of order): counted and logged.
        self.dropped: Dict[str, int] = {}

        self.buffer = StaticKeepingBuffer(cache_time=rospy.Duration(10.0))
        self.listener = tf2_ros.TransformListener(self.buffer)

        self.grid_pub = rospy.Publisher(
            "move_base/local_costmap/costmap",
            OccupancyGrid,
            queue_size=10,
            tcp_nodelay=True,
            subscriber_listener=_SendGridOnConnect(self),
        )
        self.update_pub = rospy.Publisher(
            "move_base/local_costmap/costmap_updates",
            OccupancyGridUpdate,
            queue_size=10,
            tcp_nodelay=True,
        )
        self.footprint_pub = rospy.Publisher(
            "move_base/local_costmap/footprint", PolygonStamped, queue_size=1, latch=True
        )
        self._publish_footprint()

        self._subs = [
            rospy.Subscriber(
                sensor.topic,
                LaserScan,
                self._on_scan,
                callback_args=sensor,
                queue_size=1,
                buff_size=2**24,
                tcp_nodelay=True,
            )
            for sensor in self._sensors
        ]
        # move_base's clear_costmaps: forget every obstacle (e.g. after a teleport/reset).
        self._clear_srv = rospy.Service("~clear_costmaps", Empty, self._on_clear)
        self.reconfigure_server = ReconfigureServer(
            CostmapReconfigure,
            lambda: reconfigurable_values(self.params),
            self._on_reconfigure,
            "costmap_node",
        )
        self._timer = None
        if params.publish_frequency > 0.0:
            # reset: a stock rospy.Timer's thread dies when ROS time jumps back (a simulator
            # restart) and the grid would never be published again.
            self._timer = rospy.Timer(
                rospy.Duration(1.0 / params.publish_frequency), self._on_timer, reset=True
            )

    # --- callbacks ---------------------------------------------------------------------------

    def _on_reconfigure(self, changes: Mapping[str, Any]) -> Dict[str, str]:
        with self._lock:
            old = self.params
            new, refused = reconfigure_params(old, changes)
            if new is not old:
                config = new.costmap_config()
                self.costmap = self.costmap.retuned(config)
                self.params, self.config = new, config
                if (new.footprint, new.robot_radius) != (old.footprint, old.robot_radius):
                    self._publish_footprint()
        log_changes("costmap_node", old, new, RECONFIGURABLE)
        return refused

    def _on_clear(self, _request) -> EmptyResponse:
        with self._lock:
            self._restart()
        rospy.loginfo("costmap_node: costmap cleared on request")
        return EmptyResponse()

    def _on_scan(self, msg: LaserScan, sensor: _Sensor) -> None:
        try:
            self._handle_scan(msg, sensor)
        except Exception as exc:  # a callback must never take the node down
            self._warn(f"error:{sensor.topic}", f"scan on {sensor.topic}: update failed: {exc!r}")

    def _on_timer(self, _event) -> None:
        try:
            with self._lock:
                if self._pending_stamp is not None:
                    self._publish(self._pending_stamp)
        except Exception as exc:
            self._warn("error:timer", f"costmap publish failed: {exc!r}")

    def _handle_scan(self, msg: LaserScan, sensor: _Sensor) -> None:
        try:
            scan = scan_from_msg(msg)
        except ScanError as exc:
            self._warn(f"bad:{sensor.topic}", f"scan on {sensor.topic} rejected: {exc}")
            return
        frame = msg.header.frame_id.lstrip("/")
        if not frame:
            self._warn(f"bad:{sensor.topic}", f"scan on {sensor.topic} rejected: empty frame_id")
            return
        stamp = msg.header.stamp
        try:
            sensor_pose = _pose2d(self._lookup(frame, stamp))
            robot = _pose2d(self._lookup(self.base_frame, stamp))
        except TransformError as exc:
            self._warn(f"tf:{sensor.topic}", f"scan on {sensor.topic} skipped: {exc}")
            return
        t = stamp.to_sec()
        now = rospy.get_time()
        with self._lock:
            clock_jumped = self._last_now is not None and now < self._last_now - 1e-3
            self._last_now = now
            if sensor.stamp is not None and t < sensor.stamp:
                back = sensor.stamp - t
                if not clock_jumped and back <= self.params.sensor_timeout:
                    # One late scan (reordered, a slow driver): not a new run of time.
                    self.dropped[sensor.topic] = self.dropped.get(sensor.topic, 0) + 1
                    self._warn(
                        f"order:{sensor.topic}",
                        f"scan on {sensor.topic} stamped {back:.3f} s before the last one: out "
                        f"of order, dropped ({self.dropped[sensor.topic]} so far)",
                    )
                    return
                rospy.loginfo(
                    "costmap_node: %s went back in time (%.3f -> %.3f s): costmap and tf cleared",
                    sensor.topic,
                    sensor.stamp,
                    t,
                )
                self._restart()
                self.buffer.clear()
            if self._first_stamp is None:
                self._first_stamp = t
            sensor.scan, sensor.pose, sensor.stamp = scan, sensor_pose, t
            self.costmap.update_origin(robot[0], robot[1])
            for other in self._fresh_sensors(t):
                self.costmap.mark_and_clear(other.scan, other.pose)
            self.costmap.compute_costs()
            if self.params.publish_frequency > 0.0:
                self._pending_stamp = stamp
            else:
                self._publish(stamp)
            self._publish_footprint()

    def _restart(self) -> None:
        # A fresh window, not just cleared cells: costmap_2d's origin shifts truncate toward
        # zero, so the window's cell lattice depends on where it came from; starting anew
        # makes a restarted costmap identical to a new one (the in-process training env's).
        self.costmap = LocalCostmap(self.costmap.config)
        for sensor in self._sensors:
            sensor.scan, sensor.stamp = None, None
        self._first_stamp = None
        self._published = None  # the next publish is a full grid

    def _fresh_sensors(self, t: float) -> List[_Sensor]:
        timeout = self.params.sensor_timeout
        fresh = []
        for sensor in self._sensors:
            if sensor.stamp is not None and abs(t - sensor.stamp) <= timeout:
                fresh.append(sensor)
            elif sensor.stamp is not None:
                self._warn(
                    f"stale:{sensor.topic}",
                    f"sensor {sensor.topic}: no scan for {t - sensor.stamp:.2f} s "
                    f"(sensor_timeout {timeout} s): left out of the costmap update",
                )
            elif self._first_stamp is not None and t - self._first_stamp > timeout:
                self._warn(
                    f"stale:{sensor.topic}",
                    f"sensor {sensor.topic}: no usable scan "
                    f"{t - self._first_stamp:.2f} s after the first one of any sensor",
                )
        return fresh

    # --- tf ----------------------------------------------------------------------------------

    def _lookup(self, source: str, stamp: rospy.Time) -> TransformStamped:
        """global_frame <- source at ``stamp``; else the newest within transform_tolerance.

        Polls in wall time: with sim time frozen between lock-step steps, tf2's own timeout
        (in ROS time) would never expire.
        """
        deadline = time.monotonic() + _TF_WAIT_S
        while True:
            if self.buffer.can_transform_core(self.global_frame, source, stamp)[0]:
                with contextlib.suppress(tf2_ros.TransformException):
                    return self.buffer.lookup_transform_core(self.global_frame, source, stamp)
            if time.monotonic() >= deadline:
                break
            time.sleep(0.002)
        try:
            latest = self.buffer.lookup_transform_core(self.global_frame, source, rospy.Time(0))
        except tf2_ros.TransformException as exc:
            raise TransformError(f"no transform {self.global_frame} <- {source}: {exc}") from None
        gap = abs((stamp - latest.header.stamp).to_sec())
        if gap > self.params.transform_tolerance:
            raise TransformError(
                f"transform {self.global_frame} <- {source} is {gap:.3f} s from the scan's "
                f"stamp (transform_tolerance {self.params.transform_tolerance} s)"
            )
        if gap > 0.0:
            self._warn(
                f"tf-late:{source}",
                f"no transform {self.global_frame} <- {source} at the scan's stamp within "
                f"{_TF_WAIT_S} s: used the newest, {gap:.3f} s away (within "
                f"transform_tolerance {self.params.transform_tolerance} s)",
            )
        return latest

    # --- publishing --------------------------------------------------------------------------

    def _publish(self, stamp: rospy.Time) -> None:
        """Full grid when the window moved (or first time), else the changed box (caller locks)."""
        occupancy = self.costmap.occupancy()
        origin = self.costmap.origin
        previous, previous_origin = self._published, self._published_origin
        self._published, self._published_origin = occupancy, origin
        self._published_stamp = stamp
        self._pending_stamp = None
        if previous is None or previous.shape != occupancy.shape or origin != previous_origin:
            self.grid_pub.publish(self._grid_msg())
            return
        region = grid_update_region(previous, occupancy)
        self.update_pub.publish(update_to_msg(occupancy, region, self.global_frame, stamp))

    def _grid_msg(self) -> OccupancyGrid:
        return grid_to_msg(
            self._published,
            self.config.resolution,
            self._published_origin,
            self.global_frame,
            self._published_stamp,
        )

    def current_grid_msg(self) -> Optional[OccupancyGrid]:
        """The grid consumers should hold now (for a new subscriber), or None before any."""
        with self._lock:
            return self._grid_msg() if self._published is not None else None

    def _publish_footprint(self) -> None:
        # In the base frame with stamp 0 ("latest transform"); republished with every update
        # so viewers such as rviz move it along with the robot.
        msg = PolygonStamped()
        msg.header.frame_id = self.base_frame
        msg.header.stamp = rospy.Time(0)
        msg.polygon.points = [
            Point32(x=float(x), y=float(y), z=0.0) for x, y in footprint_polygon(self.config)
        ]
        self.footprint_pub.publish(msg)

    def _warn(self, key: str, text: str) -> None:
        now = time.monotonic()
        if now - self._throttle.get(key, -math.inf) >= _WARN_PERIOD_S:
            self._throttle[key] = now
            rospy.logwarn(text)


def read_params() -> Tuple[CostmapNodeParams, List[str]]:
    return params_from(rospy.get_param("~", {}))


def main(argv: Optional[List[str]] = None) -> int:
    rospy.init_node("costmap", argv=argv if argv is not None else sys.argv)
    try:
        params, warnings = read_params()
        node = CostmapNode(params)
    except ConfigError as err:
        rospy.logfatal("costmap_node: %s", err)
        return 2
    for warning in warnings:
        rospy.logwarn("costmap_node: %s", warning)
    rospy.loginfo(
        "costmap_node up: %s, %gx%g m at %g m in %s, sensors %s",
        "event-driven" if params.publish_frequency == 0.0 else f"{params.publish_frequency} Hz",
        params.width,
        params.height,
        params.resolution,
        node.global_frame,
        ", ".join(rospy.resolve_name(s) for s in params.sensors),
    )
    # planner_node stops the robot on the costmap that then stops coming.
    lost = exit_when_master_lost("costmap_node", lambda text: node._warn("master", text))
    with contextlib.suppress(rospy.ROSInterruptException):
        rospy.spin()
    return 1 if lost else 0
