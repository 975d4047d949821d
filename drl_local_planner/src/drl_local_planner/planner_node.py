"""`rosrun drl_local_planner planner_node`: a move_base-style node hosting any local planner.

Thin adapter: message conversion, tf, timing and the action protocol live here; every
decision is a `LocalPlanner`'s, wrapped in the safety layer (`local_planner.SafeLocalPlanner`):
the learned D3QN by default, or DWA, VFH or the PPO scan policy (`_planner:=dwa|vfh|ppo`),
so a user can A/B them on their own robot through the same action server and topics.

- actionlib server `move_base` (move_base_msgs/MoveBaseAction) and `move_base_simple/goal`;
  a new goal preempts the current one.
- global plan: A* on the latched `map` (inflated by the robot radius), or an external
  nav_msgs/Path on `~plan_topic` when `~use_external_plan` is true (so the node can sit behind
  a robot's own global planner); without either, a straight line to the goal.
- reads the local costmap (+ `_updates`) of any costmap_2d publisher, `odom` and tf; the scan
  (`~scan_topic`) too when the planner reads one (VFH, PPO).
- publishes `cmd_vel` at `~controller_frequency`, `~global_plan`, `~local_goal`, `~markers`,
  `~observation` (the policy input as an image) and `~cycle_stats`.
- zero twist on success, abort, preemption, shutdown, and every cycle whose inputs are stale
  or malformed (RELIABILITY.md rows 1-5).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import asdict
from typing import Dict, List, Optional, Tuple

import actionlib
import numpy as np
import rospy
import tf2_ros
from geometry_msgs.msg import Point, PoseStamped, Twist
from move_base_msgs.msg import MoveBaseAction, MoveBaseFeedback, MoveBaseGoal, MoveBaseResult
from nav_msgs.msg import OccupancyGrid, Odometry, Path
from sensor_msgs.msg import Image, LaserScan
from std_msgs.msg import Float64MultiArray
from visualization_msgs.msg import Marker, MarkerArray

from box2d_sim.config import ConfigError, load_dataclass
from box2d_sim.pose2d import pose2d_from_transform
from drl_local_planner import ros_grid
from drl_local_planner.checkpoint import CheckpointError
from drl_local_planner.global_planner import PlanningError, plan_path
from drl_local_planner.local_planner import (
    PlannerInputs,
    ScanView,
    default_model_file,
)
from drl_local_planner.observation import observation_to_image
from drl_local_planner.planner import (
    GoalMonitor,
    GoalStatus,
    ReplanSchedule,
    compose,
    invert,
    straight_path,
    transform_path,
)
from drl_local_planner.planner_config import PlannerNodeConfig, build_planner, goal_monitor


class GoalRejected(Exception):
    """A goal that is not navigable as given (bad numbers, unknown frame, no plan)."""


def check_goal_pose(pose: PoseStamped) -> None:
    """move_base's goal checks: finite numbers and a valid quaternion about z."""
    p, q = pose.pose.position, pose.pose.orientation
    values = [p.x, p.y, p.z, q.x, q.y, q.z, q.w]
    if not all(math.isfinite(v) for v in values):
        raise GoalRejected(
            f"goal has a NaN or infinite value: position ({p.x}, {p.y}, {p.z}), "
            f"orientation ({q.x}, {q.y}, {q.z}, {q.w})"
        )
    norm = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
    if norm < 1e-6:
        raise GoalRejected("goal has a zero-length quaternion")
    if abs(q.x) / norm > 1e-3 or abs(q.y) / norm > 1e-3:
        raise GoalRejected("goal quaternion is not a rotation about z (x or y not zero)")
    if not pose.header.frame_id:
        raise GoalRejected("goal has an empty frame_id")


def transform_to_pose2d(transform) -> Tuple[float, float, float]:
    return pose2d_from_transform(transform.transform)


class PlannerNode:
    def __init__(self, cfg: PlannerNodeConfig) -> None:
        self.cfg = cfg
        self.core = build_planner(cfg)
        self.trained = bool(getattr(self.core.planner, "trained", True))
        if cfg.planner in ("d3qn", "ppo"):
            model_path = cfg.model or default_model_file(cfg.planner)
            if not self.trained:
                rospy.logwarn(
                    "planner_node: model %s is UNTRAINED (random weights): it will not "
                    "reach goals; this run only exercises the stack",
                    model_path,
                )
            rospy.set_param("~model", model_path)
            rospy.set_param("~model_trained", self.trained)
        self.period = 1.0 / cfg.controller_frequency

        self._lock = threading.Lock()
        self._new_costmap = threading.Condition(self._lock)
        self._grid: Optional[ros_grid.Grid] = None
        self._odom: Optional[Odometry] = None
        self._static_map: Optional[ros_grid.Grid] = None
        self._external_plan: Optional[Tuple[str, np.ndarray, float]] = None
        self._scan: Optional[LaserScan] = None
        self._throttle: Dict[str, float] = {}

        self.tf_buffer = tf2_ros.Buffer(cache_time=rospy.Duration(10.0))
        self.tf_listener = tf2_ros.TransformListener(self.tf_buffer)
        self._latest = rospy.Time(0)
        # Last published global plan (frame, points): an unchanged replan is not sent again.
        self._published_plan: Optional[Tuple[str, np.ndarray]] = None
        # transform_path result for (plan, transform): with a fixed map -> odom it is reused.
        self._local_plan: Optional[Tuple[np.ndarray, Tuple[float, float, float], np.ndarray]] = None

        self.cmd_pub = rospy.Publisher("cmd_vel", Twist, queue_size=1, tcp_nodelay=True)
        self.plan_pub = rospy.Publisher("~global_plan", Path, queue_size=1, latch=True)
        self.local_goal_pub = rospy.Publisher("~local_goal", PoseStamped, queue_size=1)
        self.markers_pub = rospy.Publisher("~markers", MarkerArray, queue_size=1)
        self.observation_pub = rospy.Publisher("~observation", Image, queue_size=1)
        self.stats_pub = rospy.Publisher("~cycle_stats", Float64MultiArray, queue_size=10)

        big = 2**24
        rospy.Subscriber(
            cfg.costmap_topic,
            OccupancyGrid,
            self._on_costmap,
            queue_size=1,
            buff_size=big,
            tcp_nodelay=True,
        )
        from map_msgs.msg import OccupancyGridUpdate

        rospy.Subscriber(
            cfg.costmap_topic + "_updates",
            OccupancyGridUpdate,
            self._on_costmap_update,
            queue_size=10,
            buff_size=big,
            tcp_nodelay=True,
        )
        rospy.Subscriber("odom", Odometry, self._on_odom, queue_size=1, tcp_nodelay=True)
        rospy.Subscriber("map", OccupancyGrid, self._on_map, queue_size=1, buff_size=big)
        if cfg.use_external_plan:
            rospy.Subscriber(cfg.plan_topic, Path, self._on_external_plan, queue_size=1)
        if self.core.needs_scan:
            rospy.Subscriber(cfg.scan_topic, LaserScan, self._on_scan, queue_size=1)

        self.server = actionlib.SimpleActionServer(
            "move_base", MoveBaseAction, execute_cb=self._execute, auto_start=False
        )
        self.server.start()
        self._goal_client = actionlib.SimpleActionClient("move_base", MoveBaseAction)
        rospy.Subscriber("move_base_simple/goal", PoseStamped, self._on_simple_goal, queue_size=1)
        rospy.on_shutdown(self._publish_zero)

    # --- inputs ------------------------------------------------------------------------------

    def _on_costmap(self, msg: OccupancyGrid) -> None:
        try:
            grid = ros_grid.grid_from_msg(msg)
        except ros_grid.GridError as err:
            self._warn("grid", f"costmap rejected: {err}")
            with self._lock:
                self._grid = None  # never plan on a grid we could not read
            return
        with self._lock:
            self._grid = grid
            self._new_costmap.notify_all()

    def _on_costmap_update(self, msg) -> None:
        with self._lock:
            if self._grid is None:
                return
            try:
                self._grid = ros_grid.apply_update(self._grid, msg)
                self._new_costmap.notify_all()
            except ros_grid.GridError as err:
                self._warn("grid_update", f"costmap update rejected: {err}")
                self._grid = None

    def _on_odom(self, msg: Odometry) -> None:
        with self._lock:
            self._odom = msg

    def _on_scan(self, msg: LaserScan) -> None:
        with self._lock:
            self._scan = msg

    def _on_map(self, msg: OccupancyGrid) -> None:
        try:
            grid = ros_grid.grid_from_msg(msg)
        except ros_grid.GridError as err:
            self._warn("map", f"static map rejected: {err}")
            return
        with self._lock:
            self._static_map = grid

    def _on_external_plan(self, msg: Path) -> None:
        points = np.array([[p.pose.position.x, p.pose.position.y] for p in msg.poses])
        if points.size == 0 or not np.all(np.isfinite(points)):
            self._warn("plan", "external plan rejected: empty or non-finite poses")
            return
        with self._lock:
            self._external_plan = (msg.header.frame_id, points, msg.header.stamp.to_sec())

    def _on_simple_goal(self, msg: PoseStamped) -> None:
        # move_base wraps move_base_simple/goal into an action goal the same way.
        self._goal_client.send_goal(MoveBaseGoal(target_pose=msg))

    # --- helpers -----------------------------------------------------------------------------

    def _warn(self, key: str, text: str, period: float = 5.0) -> None:
        now = time.monotonic()
        if now - self._throttle.get(key, -math.inf) >= period:
            self._throttle[key] = now
            rospy.logwarn(text)

    def _publish_zero(self) -> None:
        self.cmd_pub.publish(Twist())

    def _lookup(
        self, target: str, source: str, timeout: float = 0.05
    ) -> Tuple[Tuple[float, float, float], float]:
        """((x, y, yaw) of `source` in `target`, stamp of the newest transform); tf2 errors."""
        try:
            # The usual case, the transform is there: ask the tf core once. lookup_transform
            # would first poll can_transform, which answers the same at a multiple of the cost.
            transform = self.tf_buffer.lookup_transform_core(target, source, self._latest)
        except tf2_ros.TransformException:
            # Not (yet) available: wait for it up to the timeout, as before.
            transform = self.tf_buffer.lookup_transform(
                target, source, self._latest, rospy.Duration(timeout)
            )
        return transform_to_pose2d(transform), transform.header.stamp.to_sec()

    def _plan(self, goal_xy: Tuple[float, float]) -> np.ndarray:
        """A global plan in the global frame from the robot to the goal (GoalRejected)."""
        cfg = self.cfg
        try:
            # At start-up tf may still be filling: give it a moment before rejecting.
            (rx, ry, _), _ = self._lookup(cfg.global_frame, cfg.robot_base_frame, timeout=2.0)
        except tf2_ros.TransformException as err:
            raise GoalRejected(f"no robot pose in {cfg.global_frame}: {err}") from None
        with self._lock:
            static_map, external = self._static_map, self._external_plan
        if cfg.use_external_plan:
            if external is None:
                raise GoalRejected(f"no plan received on {cfg.plan_topic}")
            frame, points, _ = external
            if frame and frame != cfg.global_frame:
                try:
                    transform, _ = self._lookup(cfg.global_frame, frame)
                except tf2_ros.TransformException as err:
                    raise GoalRejected(f"cannot transform the plan from {frame}: {err}") from None
                points = transform_path(points, transform)
            return points
        if static_map is None:
            return straight_path((rx, ry), goal_xy)
        if static_map.frame_id and static_map.frame_id != cfg.global_frame:
            raise GoalRejected(f"static map is in {static_map.frame_id}, not {cfg.global_frame}")
        try:
            return plan_path(
                static_map.data,
                static_map.resolution,
                static_map.origin,
                (rx, ry),
                goal_xy,
                cfg.robot_radius,
                allow_unknown=cfg.allow_unknown,
            )
        except PlanningError as err:
            raise GoalRejected(str(err)) from None

    def _goal_in_global_frame(self, pose: PoseStamped) -> Tuple[float, float]:
        check_goal_pose(pose)
        x, y = pose.pose.position.x, pose.pose.position.y
        if pose.header.frame_id.lstrip("/") == self.cfg.global_frame:
            return (x, y)
        try:
            (tx, ty, yaw), _ = self._lookup(self.cfg.global_frame, pose.header.frame_id.lstrip("/"))
        except tf2_ros.TransformException as err:
            raise GoalRejected(f"goal frame {pose.header.frame_id!r} is unknown: {err}") from None
        c, s = math.cos(yaw), math.sin(yaw)
        return (tx + c * x - s * y, ty + s * x + c * y)

    # --- the goal loop ---------------------------------------------------------------------

    def _execute(self, goal: MoveBaseGoal) -> None:
        result = MoveBaseResult()
        try:
            goal_xy = self._goal_in_global_frame(goal.target_pose)
            path = self._plan(goal_xy)
        except GoalRejected as err:
            self._publish_zero()
            rospy.logwarn("goal rejected: %s", err)
            self.server.set_aborted(result, f"goal rejected: {err}")
            return
        self._published_plan = None  # a new goal always gets its plan published
        self._publish_path(path)
        self.core.reset(goal_xy, path)
        now = rospy.get_time()
        monitor = goal_monitor(self.cfg, goal_xy, now)
        replan = ReplanSchedule(self.cfg.planner_frequency, now)
        rate = rospy.Rate(self.cfg.controller_frequency, reset=True)
        rospy.loginfo("new goal (%.2f, %.2f) in %s", goal_xy[0], goal_xy[1], self.cfg.global_frame)
        while not rospy.is_shutdown():
            if self.server.is_preempt_requested():
                self._publish_zero()
                self.server.set_preempted(result, "preempted by a new goal or a cancel")
                return
            now = rospy.get_time()
            status, robot_xy = self._cycle(path, monitor, now)
            if robot_xy is not None:
                feedback = MoveBaseFeedback()
                feedback.base_position.header.frame_id = self.cfg.global_frame
                feedback.base_position.header.stamp = rospy.Time.from_sec(now)
                feedback.base_position.pose.position.x = robot_xy[0]
                feedback.base_position.pose.position.y = robot_xy[1]
                feedback.base_position.pose.orientation.w = 1.0
                self.server.publish_feedback(feedback)
            if status == GoalStatus.SUCCEEDED:
                self._publish_zero()
                self.server.set_succeeded(result, monitor.reason)
                return
            if status == GoalStatus.ABORTED:
                self._publish_zero()
                rospy.logwarn("goal aborted: %s", monitor.reason)
                self.server.set_aborted(result, monitor.reason)
                return
            if replan.due(now):
                try:
                    path = self._plan(goal_xy)
                    self._publish_path(path)
                except GoalRejected as err:
                    self._warn("replan", f"replanning failed, keeping the old plan: {err}")
            try:
                self._wait_for_next_cycle(rate, now)
            except rospy.ROSInterruptException:
                break
        self._publish_zero()
        if self.server.is_active():
            self.server.set_aborted(result, "planner shutting down")

    def _wait_for_next_cycle(self, rate, cycle_start: float) -> None:
        if not self.cfg.cycle_on_costmap:
            rate.sleep()
            return
        # No faster than controller_frequency: a new map within the period waits its turn.
        with self._lock:
            stamp = self._grid.stamp if self._grid is not None else None
        earliest = cycle_start + 0.9 * self.period
        while rospy.get_time() < earliest and not rospy.is_shutdown():
            rospy.sleep(0.002)
        with self._lock:
            current = self._grid.stamp if self._grid is not None else None
            if current == stamp:
                # Wall-clock wait, bounded: a costmap that never comes still gives a cycle
                # (which then sees the stale input and sends zero).
                self._new_costmap.wait(timeout=self.period)

    def _cycle(self, path_global: np.ndarray, monitor: GoalMonitor, now: float):
        """One control cycle; publishes cmd_vel. Returns (goal status, robot xy in global)."""
        cfg = self.cfg
        t0 = time.perf_counter()
        with self._lock:
            grid, odom, scan_msg = self._grid, self._odom, self._scan
        if grid is None or odom is None:
            missing = "costmap" if grid is None else "odom"
            self._warn("missing", f"no valid {missing} yet: zero twist")
            self._publish_zero()
            return GoalStatus.ACTIVE, None
        try:
            robot_local, tf_stamp = self._lookup(grid.frame_id, cfg.robot_base_frame)
            global_to_local, _ = self._lookup(grid.frame_id, cfg.global_frame)
            # Two lookups per cycle: the robot in the global frame follows from these.
            robot_global = compose(invert(global_to_local), robot_local)
        except tf2_ros.TransformException as err:
            self._warn("tf", f"tf lookup failed: {err}: zero twist")
            self.core.stop(["tf"])
            self._publish_zero()
            return GoalStatus.ACTIVE, None
        status = monitor.update(now, robot_global[:2])
        if status != GoalStatus.ACTIVE:
            return status, robot_global[:2]
        stamps = {"costmap": grid.stamp, "odom": odom.header.stamp.to_sec()}
        if now - tf_stamp > cfg.transform_tolerance:
            self._warn(
                "tf_old",
                f"transform {grid.frame_id} <- {cfg.robot_base_frame} is "
                f"{now - tf_stamp:.2f} s old (> {cfg.transform_tolerance} s): zero twist",
            )
            self.core.stop(["tf too old"])
            self._publish_zero()
            return status, robot_global[:2]
        path_local = self._plan_in(path_global, global_to_local)
        scan = None
        if self.core.needs_scan:
            scan, scan_stamp = self._scan_in(scan_msg, grid.frame_id)
            stamps["scan"] = scan_stamp
        twist = odom.twist.twist
        decision = self.core.decide(
            PlannerInputs(
                grid=grid.data,
                resolution=grid.resolution,
                origin=grid.origin,
                robot_pose=robot_local,
                velocity=(twist.linear.x, twist.angular.z),
                plan=path_local,
                now=now,
                stamps=stamps,
                scan=scan,
            )
        )
        command = Twist()
        command.linear.x, command.angular.z = decision.command
        self.cmd_pub.publish(command)
        # The command is out: everything below (logs, statistics, visualisation) comes after
        # it and is not part of the measured compute time.
        compute_ms = 1e3 * (time.perf_counter() - t0)
        if decision.reasons:
            self._warn("safety", "command zeroed: " + "; ".join(decision.reasons))
        self.stats_pub.publish(Float64MultiArray(data=[compute_ms, now - grid.stamp]))
        self._publish_debug(decision, grid.frame_id, robot_local)
        return status, robot_global[:2]

    def _scan_in(self, msg: Optional[LaserScan], frame: str):
        """(ScanView in `frame`, its stamp) or (None, None): a missing, malformed or
        untransformable scan leaves the stamp None, which the staleness guard stops on."""
        if msg is None:
            return None, None
        try:
            reading = ros_grid.scan_from_msg(msg)
            laser_pose, _ = self._lookup(frame, msg.header.frame_id.lstrip("/"))
        except (ros_grid.ScanError, tf2_ros.TransformException) as err:
            self._warn("scan", f"scan unusable: {err}: zero twist")
            return None, None
        view = ScanView(
            angle_min=reading.angle_min,
            angle_increment=reading.angle_increment,
            range_min=reading.range_min,
            range_max=reading.range_max,
            ranges=reading.ranges,
            laser_pose=laser_pose,
            stamp=msg.header.stamp.to_sec(),
        )
        return view, view.stamp

    def _plan_in(self, path_global: np.ndarray, transform: Tuple[float, float, float]):
        """The plan in the costmap frame; the last result again for the same plan and transform."""
        cached = self._local_plan
        if cached is not None and cached[0] is path_global and cached[1] == transform:
            return cached[2]
        path_local = transform_path(path_global, transform)
        # Handed to the observation builder every cycle: read-only, so no one alters the copy.
        path_local.flags.writeable = False
        self._local_plan = (path_global, transform, path_local)
        return path_local

    # --- visualisation ---------------------------------------------------------------------

    def _publish_path(self, path: np.ndarray) -> None:
        last = self._published_plan
        if last is not None and last[0] == self.cfg.global_frame and np.array_equal(last[1], path):
            return  # latched: subscribers already hold this plan
        self._published_plan = (self.cfg.global_frame, np.array(path, copy=True))
        msg = Path()
        msg.header.frame_id = self.cfg.global_frame
        msg.header.stamp = rospy.Time.now()
        for x, y in path:
            pose = PoseStamped()
            pose.header = msg.header
            pose.pose.position.x, pose.pose.position.y = float(x), float(y)
            pose.pose.orientation.w = 1.0
            msg.poses.append(pose)
        self.plan_pub.publish(msg)

    def _publish_debug(self, decision, frame: str, robot_pose) -> None:
        # Each topic is built only for subscribers: nobody watching costs nothing.
        want_goal = decision.local_goal is not None and self.local_goal_pub.get_num_connections()
        want_image = decision.observation is not None and self.observation_pub.get_num_connections()
        want_markers = self.markers_pub.get_num_connections()
        if not (want_goal or want_image or want_markers):
            return
        stamp = rospy.Time.now()
        x, y, yaw = robot_pose
        if want_goal:
            gx, gy = decision.local_goal
            goal = PoseStamped()
            goal.header.frame_id, goal.header.stamp = frame, stamp
            goal.pose.position.x = x + math.cos(yaw) * gx - math.sin(yaw) * gy
            goal.pose.position.y = y + math.sin(yaw) * gx + math.cos(yaw) * gy
            goal.pose.orientation.w = 1.0
            self.local_goal_pub.publish(goal)
        if want_image:
            pixels = observation_to_image(decision.observation)
            image = Image(
                height=pixels.shape[0],
                width=pixels.shape[1],
                encoding="mono8",
                is_bigendian=0,
                step=pixels.shape[1],
                data=pixels.tobytes(),
            )
            image.header.stamp, image.header.frame_id = stamp, self.cfg.robot_base_frame
            self.observation_pub.publish(image)
        if want_markers:
            v, w = decision.command
            arrow = Marker(type=Marker.ARROW, action=Marker.ADD, ns="command", id=0)
            arrow.header.frame_id, arrow.header.stamp = self.cfg.robot_base_frame, stamp
            arrow.scale.x, arrow.scale.y, arrow.scale.z = 0.03, 0.06, 0.06
            red = 1.0 if decision.reasons else 0.1
            arrow.color.r, arrow.color.g, arrow.color.b, arrow.color.a = red, 0.8, 0.2, 1.0
            # The arc the command drives in one second, drawn as start -> end point.
            end = (v * math.cos(w / 2.0), v * math.sin(w / 2.0))
            arrow.points = [Point(0, 0, 0.1), Point(end[0] + 1e-3, end[1], 0.1)]
            arrow.pose.orientation.w = 1.0
            self.markers_pub.publish(MarkerArray(markers=[arrow]))


def read_config() -> PlannerNodeConfig:
    params = rospy.get_param("~", {})
    # Parameters this node writes itself on start-up (a restart finds them set).
    for own in ("model_trained",):
        params.pop(own, None)
    return load_dataclass(PlannerNodeConfig, params, where="~")


def main(argv: Optional[List[str]] = None) -> int:
    rospy.init_node("planner", argv=argv if argv is not None else sys.argv)
    try:
        cfg = read_config()
        node = PlannerNode(cfg)
    except (ConfigError, CheckpointError) as err:
        rospy.logfatal("planner_node: %s", err)
        return 2
    rospy.loginfo("planner_node up: %s", {k: v for k, v in asdict(cfg).items() if v != ""})
    rospy.spin()  # callbacks and the action thread hold `node`; zero twist on shutdown
    node._publish_zero()
    return 0
