"""`rosrun box2d_sim sim_node`: the thin ROS 1 adapter around the simulator core.

The node owns timing and message conversion only. Physics, sensors and scenarios are the
core's (`World.step`, plugins, scenario generator), so a step here is exactly a step in the
in-process training env.

Two modes (`~mode`):
- `free_run` (default): steps one control period at a time at `~real_time_factor` x wall
  time (0 = as fast as possible), like Gazebo or flatland.
- `lockstep`: nothing moves until a client calls `~step`; the reply comes after physics ran
  and every message of that period was written to its subscribers (training bridge).

Topics use relative names (`scan`, `odom`, `tf`, `clock`, `map`), so in the root namespace
they are the usual `/scan`, `/tf`, `/clock`; several worlds run as several nodes in their own
namespaces (`ROS_NAMESPACE=w1 rosrun box2d_sim sim_node`), each with its own tf and clock.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import sys
import threading
import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Tuple

import rospy
from geometry_msgs.msg import Point, Twist
from nav_msgs.msg import OccupancyGrid, Odometry
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import LaserScan
from tf2_msgs.msg import TFMessage
from visualization_msgs.msg import MarkerArray

from box2d_sim import ros_messages as rm
from box2d_sim.config import load_dataclass
from box2d_sim.errors import CommandError, ConfigError, ScenarioError, SimError
from box2d_sim.loaders import load_world
from box2d_sim.master_watch import exit_when_master_lost
from box2d_sim.msg import Collision
from box2d_sim.simulation import Simulation, SimulationConfig, default_world_file
from box2d_sim.srv import Reset, ResetResponse, Step, StepResponse


@dataclass
class SimNodeConfig:
    """Private parameters of sim_node (read once at start; unknown keys are errors)."""

    mode: str = "free_run"
    """`free_run` (steps on its own at real_time_factor) or `lockstep` (only on ~step)."""
    real_time_factor: float = 1.0
    """Free-run speed: sim seconds per wall second; 0 = as fast as possible."""
    publish_clock: bool = True
    """Publish `clock` and set `/use_sim_time` so other nodes follow sim time."""
    map_frame: str = "map"
    odom_frame: str = "odom"
    base_frame: str = "base_link"
    map_resolution: float = 0.05
    """Cell size of the latched `map` raster of the static world [m]."""
    publish_map_odom_tf: bool = True
    """Publish the identity map -> odom on tf_static; false when amcl or SLAM provides it."""
    simulation: Dict[str, Any] = field(default_factory=dict)
    """Everything about the world itself; see box2d_sim.simulation.SimulationConfig."""

    def __post_init__(self) -> None:
        if self.mode not in ("free_run", "lockstep"):
            raise ConfigError(f"~mode must be 'free_run' or 'lockstep', got {self.mode!r}")
        if not (math.isfinite(self.real_time_factor) and self.real_time_factor >= 0.0):
            raise ConfigError(
                f"~real_time_factor must be a finite number >= 0, got {self.real_time_factor!r}"
            )
        if not (math.isfinite(self.map_resolution) and self.map_resolution > 0.0):
            raise ConfigError(f"~map_resolution must be > 0, got {self.map_resolution!r}")


# Keys of SimNodeConfig live at the top of `~`; the others are the simulation's.
_NODE_KEYS = {
    "mode",
    "real_time_factor",
    "publish_clock",
    "map_frame",
    "odom_frame",
    "base_frame",
    "map_resolution",
    "publish_map_odom_tf",
}


# Settings only the scenario generator reads: with a world file they would be ignored.
GENERATOR_ONLY = (
    "arena_size",
    "family",
    "num_moving_obstacles",
    "num_static_obstacles",
    "physics_hz",
    "robot_model",
)


def generator_params_warning(params: Dict[str, Any], sim_config: SimulationConfig) -> str:
    """The warning for generator-only parameters given with a world file (they have no
    effect: the file sets its own obstacles, physics and robots), or "" when there are none.

    A warning, not an error: a caller that keeps one parameter set for both kinds of world
    (the ROS bridge env does) must still start; it just must not be silent."""
    if sim_config.generate:
        return ""
    given = [key for key in GENERATOR_ONLY if key in params]
    if not given:
        return ""
    return (
        f"{', '.join('~' + key for key in given)}: only read by the scenario generator "
        f"(~generate:=true); ignored with the world file {sim_config.world_file or 'default'}, "
        "which sets its own"
    )


def with_file_start(sim_config: SimulationConfig) -> SimulationConfig:
    """World files: the start pose as SimulationConfig.start_pose (checked by the simulation:
    inside the world, footprint clear of obstacles), the file's own robot pose when none is
    given, so that a file that puts the robot inside a box or outside its bounds is refused."""
    if sim_config.generate or sim_config.start_pose is not None:
        return sim_config
    spec = load_world(sim_config.world_file or default_world_file())
    entry = next((r for r in spec.robots if r.name == sim_config.robot_name), None)
    if entry is None:
        return sim_config  # Simulation names the missing robot
    return dataclasses.replace(sim_config, start_pose=[float(v) for v in entry.pose])


def split_params(params: Dict[str, Any]) -> Dict[str, Any]:
    node = {key: value for key, value in params.items() if key in _NODE_KEYS}
    node["simulation"] = {key: value for key, value in params.items() if key not in _NODE_KEYS}
    return node


class SimNode:
    def __init__(self, config: SimNodeConfig, sim_config: SimulationConfig) -> None:
        self.config = config
        self.sim = Simulation(sim_config)
        self._lock = threading.Lock()
        self._throttle: Dict[str, float] = {}

        # Synchronous publishers (no queue_size): publish() has written the message to every
        # subscriber socket before it returns, so a ~step reply follows its data on the wire.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SyntaxWarning)
            self.scan_pub = rospy.Publisher("scan", LaserScan, tcp_nodelay=True)
            self.odom_pub = rospy.Publisher("odom", Odometry, tcp_nodelay=True)
            self.tf_pub = rospy.Publisher("tf", TFMessage, tcp_nodelay=True)
            self.clock_pub = rospy.Publisher("clock", Clock, tcp_nodelay=True)
            self.truth_pub = rospy.Publisher("~ground_truth", Odometry, tcp_nodelay=True)
            self.collision_pub = rospy.Publisher("~collision", Collision, tcp_nodelay=True)
        self.markers_pub = rospy.Publisher("~markers", MarkerArray, queue_size=2)
        self.tf_static_pub = rospy.Publisher("tf_static", TFMessage, queue_size=1, latch=True)
        self.map_pub = rospy.Publisher("map", OccupancyGrid, queue_size=1, latch=True)

        if config.publish_clock:
            rospy.set_param("/use_sim_time", True)
        self._publish_world_static()
        self._publish_step_messages(self.sim.last_report)

        rospy.Subscriber("cmd_vel", Twist, self._on_cmd_vel, queue_size=1, tcp_nodelay=True)
        rospy.Service("~reset", Reset, self._on_reset)
        rospy.Service("~step", Step, self._on_step)

    # --- callbacks ---------------------------------------------------------------------------

    def _on_cmd_vel(self, msg: Twist) -> None:
        with self._lock:
            self._apply_command(msg.linear.x, msg.angular.z)

    def _apply_command(self, v: float, w: float) -> None:
        try:
            clamped = self.sim.command(v, w)
        except CommandError as err:
            # A non-finite command never moves the robot: it stops and says why.
            self._warn_throttled("bad_cmd", f"cmd_vel rejected, robot stopped: {err}")
            self.sim.stop()
            return
        if clamped:
            self._warn_throttled(
                "clamped", f"cmd_vel ({v:.3g}, {w:.3g}) outside the drive limits: clamped"
            )

    def _on_reset(self, req) -> ResetResponse:
        overrides = {
            "num_static": req.num_static_obstacles if req.num_static_obstacles >= 0 else None,
            "num_moving": req.num_moving_obstacles if req.num_moving_obstacles >= 0 else None,
            "min_goal_distance": req.min_goal_distance if req.min_goal_distance > 0 else None,
            "max_goal_distance": req.max_goal_distance if req.max_goal_distance > 0 else None,
            "arena_size": req.arena_size if req.arena_size > 0 else None,
            "family": req.family or None,
        }
        seed: Optional[int] = req.seed if req.seed >= 0 else None
        if req.use_start:
            overrides["start"] = (req.start_pose.x, req.start_pose.y, req.start_pose.theta)
        if req.use_goal:
            overrides["goal"] = (req.goal_pose.x, req.goal_pose.y)
        with self._lock:
            try:
                episode = self.sim.reset(seed=seed, **overrides)
            except SimError as err:
                rospy.logerr("~reset refused: %s", err)
                return ResetResponse(success=False, message=str(err))
            self._publish_world_static()
            self._publish_step_messages(self.sim.last_report)
            return ResetResponse(
                success=True,
                message="",
                start=rm.pose2d(episode.start),
                goal=rm.pose2d((*episode.goal[:2], 0.0)),
                world_id=episode.world_id,
                stamp=rm.to_ros_time(self.sim.time),
            )

    def _on_step(self, req) -> StepResponse:
        if self.config.mode != "lockstep":
            return StepResponse(
                success=False, message="~step is only served in lockstep mode (~mode:=lockstep)"
            )
        with self._lock:
            if req.use_command:
                self._apply_command(req.command.linear.x, req.command.angular.z)
            report = self.sim.step()
            self._publish_step_messages(report)
            return self._step_response(report)

    def _step_response(self, report) -> StepResponse:
        hits = sorted({c.hit for c in report.collisions})
        return StepResponse(
            success=True,
            message="",
            stamp=rm.to_ros_time(self.sim.stamp(report.time)),
            step_count=self.sim.step_count,
            collision=bool(hits),
            hit=hits,
            pose=rm.pose2d(self.sim.robot_pose()),
        )

    # --- publishing --------------------------------------------------------------------------

    def _publish_world_static(self) -> None:
        stamp = rm.to_ros_time(self.sim.time)
        grid, origin = self.sim.rasterize(self.config.map_resolution)
        self.map_pub.publish(
            rm.occupancy_grid(
                grid, self.config.map_resolution, origin, self.config.map_frame, stamp
            )
        )
        statics = []
        if self.config.publish_map_odom_tf:
            statics.append(
                rm.transform(self.config.map_frame, self.config.odom_frame, (0, 0, 0), stamp)
            )
        for frame, offset in self.sim.sensor_frames():
            statics.append(rm.transform(self.config.base_frame, frame, offset, stamp))
        self.tf_static_pub.publish(TFMessage(transforms=statics))

    def _publish_step_messages(self, report) -> None:
        cfg = self.config
        stamp = rm.to_ros_time(self.sim.stamp(report.time))
        if cfg.publish_clock:
            self.clock_pub.publish(Clock(clock=stamp))
        pose, twist = self.sim.robot_pose(), self.sim.robot_velocity()
        # The simulated odometry is the ground truth, so map -> odom stays the identity.
        self.tf_pub.publish(
            TFMessage(transforms=[rm.transform(cfg.odom_frame, cfg.base_frame, pose, stamp)])
        )
        self.odom_pub.publish(rm.odometry(pose, twist, stamp, cfg.odom_frame, cfg.base_frame))
        self.truth_pub.publish(rm.odometry(pose, twist, stamp, cfg.map_frame, cfg.base_frame))
        for reading in self.sim.laser_readings(report):
            self.scan_pub.publish(
                rm.laser_scan(
                    reading,
                    rm.to_ros_time(self.sim.stamp(reading.stamp)),
                    reading.frame,
                    self.sim.scan_period,
                )
            )
        if report.collisions:
            self.collision_pub.publish(self._collision_msg(report, stamp))
        if self.markers_pub.get_num_connections() > 0:
            self.markers_pub.publish(self._markers(stamp))

    def _markers(self, stamp) -> MarkerArray:
        """Static obstacles (grey outlines), people (orange discs), the robot (blue)."""
        frame = self.config.map_frame
        world = self.sim.world
        geometry = world.static_geometry()
        markers = []
        grey, orange, blue = (
            rm.color(0.4, 0.4, 0.4),
            rm.color(1.0, 0.5, 0.0),
            rm.color(0.1, 0.3, 1.0),
        )
        for i, polygon in enumerate(geometry.polygons):
            markers.append(rm.polygon_marker(i, "static", polygon, frame, stamp, grey))
        for i, (cx, cy, r) in enumerate(geometry.circles):
            markers.append(rm.disc_marker(i, "static_circles", (cx, cy), r, frame, stamp, grey))
        for i, (cx, cy, r) in enumerate(world.moving_circles()):
            markers.append(rm.disc_marker(i, "moving", (cx, cy), r, frame, stamp, orange, 1.7))
        circle, polygon = self.sim.robot.footprint_world()
        if circle is not None:
            # Drawn a little inside the true outline, so a costmap footprint display on top of
            # the same robot stays visible around it.
            body = 0.75 * circle[2]
            markers.append(rm.disc_marker(0, "robot", circle[:2], body, frame, stamp, blue, 0.3))
        else:
            markers.append(rm.polygon_marker(0, "robot", polygon, frame, stamp, blue, 0.05))
        return MarkerArray(markers=markers)

    def _collision_msg(self, report, stamp) -> Collision:
        msg = Collision()
        msg.header.stamp = stamp
        msg.header.frame_id = self.config.map_frame
        msg.robot = self.sim.robot_name
        msg.hit = [c.hit for c in report.collisions]
        msg.points = [Point(x=float(c.point[0]), y=float(c.point[1])) for c in report.collisions]
        return msg

    def _warn_throttled(self, key: str, text: str, period: float = 2.0) -> None:
        now = time.monotonic()
        if now - self._throttle.get(key, -math.inf) >= period:
            self._throttle[key] = now
            rospy.logwarn(text)

    # --- free run ----------------------------------------------------------------------------

    def spin(self) -> None:
        if self.config.mode == "lockstep":
            rospy.spin()
            return
        factor = self.config.real_time_factor
        wall_start, sim_start = time.monotonic(), self.sim.time
        while not rospy.is_shutdown():
            with self._lock:
                report = self.sim.step()
                self._publish_step_messages(report)
                sim_elapsed = self.sim.time - sim_start
            if sim_elapsed < 0:  # a reset moved time back: restart the pacing reference
                wall_start, sim_start = time.monotonic(), self.sim.time
                continue
            if factor > 0.0:
                # Pace against the start, not the last step, so errors never accumulate.
                delay = wall_start + sim_elapsed / factor - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                elif delay < -1.0:
                    wall_start, sim_start = time.monotonic(), self.sim.time


def read_config() -> Tuple[SimNodeConfig, SimulationConfig]:
    params = rospy.get_param("~", {})
    if not isinstance(params, dict):
        raise ConfigError("private parameters of sim_node must form a dictionary")
    node_config = load_dataclass(SimNodeConfig, split_params(params), where="~")
    sim_config = load_dataclass(SimulationConfig, node_config.simulation, where="~")
    return node_config, sim_config


def main(argv: Optional[List[str]] = None) -> int:
    rospy.init_node("sim", argv=argv if argv is not None else sys.argv)
    try:
        node_config, sim_config = read_config()
        ignored = generator_params_warning(node_config.simulation, sim_config)
        if ignored:
            rospy.logwarn("sim_node: %s", ignored)
        file_start = sim_config.start_pose is None and not sim_config.generate
        try:
            node = SimNode(node_config, with_file_start(sim_config))
        except ScenarioError as err:
            if not file_start:
                raise
            where = f"the world file's pose of robot {sim_config.robot_name!r}"
            raise ScenarioError(f"{where}: {err}") from None
    except SimError as err:
        rospy.logfatal("sim_node: %s", err)
        return 2
    rospy.loginfo(
        "sim_node up: mode=%s, world %s, control period %.3f s",
        node_config.mode,
        node.sim.world_id,
        node.sim.control_period,
    )
    lost = exit_when_master_lost("sim_node", lambda text: node._warn_throttled("master", text))
    with contextlib.suppress(rospy.ROSInterruptException):
        node.spin()
    return 1 if lost else 0
