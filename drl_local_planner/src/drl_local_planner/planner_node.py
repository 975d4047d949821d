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
- a restarted master no longer knows the node (rospy registers once): zero twist, the goal
  aborted with that reason, exit status 1 for a supervisor to start the node again.
- dynamic_reconfigure (``cfg/Planner.cfg``): limits, stop zone, tolerances, patience,
  replanning and oscillation settings while running, each change checked as at start
  (``planner_config.reconfigure``); the current goal gets them from its next cycle.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import asdict
from typing import Any, Dict, List, Mapping, Optional, Tuple

import actionlib
import numpy as np
import rospy
import tf2_ros
from geometry_msgs.msg import Point, PoseStamped, Twist
from move_base_msgs.msg import MoveBaseAction, MoveBaseFeedback, MoveBaseGoal, MoveBaseResult
from nav_msgs.msg import OccupancyGrid, Odometry, Path
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image, LaserScan
from std_msgs.msg import Float64MultiArray
from visualization_msgs.msg import Marker, MarkerArray

from box2d_sim.config import ConfigError
from box2d_sim.master_watch import start_master_watch
from box2d_sim.pose2d import pose2d_from_transform
from drl_local_planner import ros_grid
from drl_local_planner.cfg import PlannerConfig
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
    disc_blocked,
    invert,
    nearest_free_point,
    straight_path,
    transform_path,
    turn_to_yaw,
)
from drl_local_planner.planner_config import (
    RECONFIGURABLE,
    PlannerNodeConfig,
    build_planner,
    goal_monitor,
    load_config,
    reconfigure,
    recovery_config,
    retune_goal,
    retune_planner,
)
from drl_local_planner.reconfigure_server import ReconfigureServer, log_changes
from drl_local_planner.recovery import GoalRecovery
from drl_local_planner.ros_time import (
    StaticKeepingBuffer,
    make_action_server_survive_time_jumps,
    publish_and_flush,
    rebase_action_server,
)
from drl_local_planner.safety import ClockWatchdog, CostmapView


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


def _links(subscriber) -> int:
    """Publishers a subscriber is connected to; -1 (unknown) for one being replaced."""
    try:
        return int(subscriber.get_num_connections())
    except Exception:  # unregistered while we looked (a resubscription under way)
        return -1


class QuietSimpleActionClient(actionlib.SimpleActionClient):
    """A SimpleActionClient that loses no transition of its goal and ignores old goals.

    The stock client logs "Got a transition callback on a goal handle that we're not
    tracking" in two cases. (1) A goal the server ends at once (an immediate abort): its
    transition can come from the status thread before ``send_goal`` has stored the new
    handle, and the stock client drops it, so the caller waits for a result that never
    comes. Here such a transition is kept and replayed once the handle is stored. (2) The
    late status of a goal it replaced (finished goals stay listed for
    ``status_list_timeout``): ignored, as it is no error.
    """

    def __init__(self, *args, **kwargs) -> None:
        self._sending = False
        self._early: List = []
        self._early_lock = threading.Lock()
        super().__init__(*args, **kwargs)

    def send_goal(self, goal, done_cb=None, active_cb=None, feedback_cb=None):
        with self._early_lock:
            self._sending, self._early = True, []
        try:
            super().send_goal(goal, done_cb, active_cb, feedback_cb)
        finally:
            with self._early_lock:
                self._sending, early = False, self._early
                self._early = []
        if any(gh == self.gh for gh in early):
            # Once: the handler reads the goal's current state, the last transition's.
            super()._handle_transition(self.gh)

    def _handle_transition(self, gh):
        if gh != self.gh:
            with self._early_lock:
                if self._sending:
                    self._early.append(gh)  # perhaps the new goal's, before its handle
            return
        super()._handle_transition(gh)

    def _handle_feedback(self, gh, feedback):
        if gh != self.gh:
            return
        super()._handle_feedback(gh, feedback)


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
        self.recovery_cfg = recovery_config(cfg)
        # Per goal (the action thread's): the recovery sequence and the oscillation check.
        self._recovery = GoalRecovery(self.recovery_cfg, self.period)
        # The running goal's bookkeeping, for dynamic_reconfigure to retune; this lock orders
        # a reconfiguration against a goal's start (which reads self.cfg).
        self._monitor: Optional[GoalMonitor] = None
        self._replan: Optional[ReplanSchedule] = None
        self._cfg_lock = threading.Lock()

        self._lock = threading.Lock()
        self._cmd_lock = threading.Lock()  # orders the shutdown zero after any command
        self._new_costmap = threading.Condition(self._lock)
        self._grid: Optional[ros_grid.Grid] = None
        self._odom: Optional[Odometry] = None
        self._static_map: Optional[ros_grid.Grid] = None
        # (frame, points, stamp or None): None for stamp 0 ("now") or after a time jump.
        self._external_plan: Optional[Tuple[str, np.ndarray, Optional[float]]] = None
        self._plan_withdrawn = False  # an empty plan came: the global planner has no path
        self._scan: Optional[LaserScan] = None
        self._throttle: Dict[str, float] = {}
        # Malformed messages dropped, per input: counted and logged, never kept.
        self.dropped: Dict[str, int] = {}
        # After a dropped full grid or update, the updates that follow patch a grid we do not
        # hold: they wait for the next full grid (asked for by subscribing again).
        self._await_full_grid = False
        self._resubscribing = False
        # The stamps' clock watched in wall time: a stopped or jumping sim clock.
        self._sim_time = not rospy.rostime.is_wallclock()
        self._clock = ClockWatchdog(cfg.clock_timeout)
        self._time_shift = 0.0  # backward jumps since the goal loop last looked
        # Set once the master no longer knows this node (restarted): stop, abort, exit.
        self.master_lost: Optional[str] = None

        self.tf_buffer = StaticKeepingBuffer(cache_time=rospy.Duration(10.0))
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
        self.current_goal_pub = rospy.Publisher(
            "move_base/current_goal", PoseStamped, queue_size=1, latch=True
        )

        big = 2**24
        self._costmap_sub = self._subscribe_costmap()
        from map_msgs.msg import OccupancyGridUpdate

        rospy.Subscriber(
            cfg.costmap_topic + "_updates",
            OccupancyGridUpdate,
            self._on_costmap_update,
            queue_size=10,
            buff_size=big,
            tcp_nodelay=True,
        )
        self._odom_sub = rospy.Subscriber(
            "odom", Odometry, self._on_odom, queue_size=1, tcp_nodelay=True
        )
        rospy.Subscriber("map", OccupancyGrid, self._on_map, queue_size=1, buff_size=big)
        if cfg.use_external_plan:
            rospy.Subscriber(cfg.plan_topic, Path, self._on_external_plan, queue_size=1)
        self._scan_sub = None
        if self.core.needs_scan:
            self._scan_sub = rospy.Subscriber(
                cfg.scan_topic, LaserScan, self._on_scan, queue_size=1
            )
        if self._sim_time:
            self._clock_sub = rospy.Subscriber(
                "/clock", Clock, self._on_clock, queue_size=1, tcp_nodelay=True
            )

        self.server = actionlib.SimpleActionServer(
            "move_base", MoveBaseAction, execute_cb=self._execute, auto_start=False
        )
        from nav_msgs.srv import GetPlan
        from std_srvs.srv import Empty

        rospy.Service("move_base/make_plan", GetPlan, self._on_make_plan)
        rospy.Service("move_base/clear_costmaps", Empty, self._on_clear_costmaps)
        make_action_server_survive_time_jumps(self.server.action_server)
        self.server.start()
        self._goal_client = QuietSimpleActionClient("move_base", MoveBaseAction)
        rospy.Subscriber("move_base_simple/goal", PoseStamped, self._on_simple_goal, queue_size=1)
        rospy.on_shutdown(self._publish_shutdown_zero)
        self._watch_master()
        self.reconfigure_server = ReconfigureServer(
            PlannerConfig, self._reconfigurable_values, self._on_reconfigure, "planner_node"
        )

    # --- dynamic_reconfigure -----------------------------------------------------------------

    def _reconfigurable_values(self) -> Dict[str, Any]:
        return {name: getattr(self.cfg, name) for name in RECONFIGURABLE}

    def _on_reconfigure(self, changes: Mapping[str, Any]) -> Dict[str, str]:
        """Check `changes` as at start and apply the good ones to the planner, the safety
        layer and the running goal; name -> why for the refused ones."""
        with self._cfg_lock:
            old = self.cfg
            new, refused = reconfigure(old, changes)
            if new is not old:
                retune_planner(self.core, new)
                self.recovery_cfg = recovery_config(new)
                retune_goal(new, self._monitor, self._replan, self._recovery)
                self.cfg = new
        log_changes("planner_node", old, new, RECONFIGURABLE)
        return refused

    # --- the master --------------------------------------------------------------------------

    def _watch_master(self) -> None:
        """Once a second (wall time): does the master still know this node? When it was
        restarted it does not, and never will (rospy registers once): the robot stops, the
        goal is aborted with the reason and the node exits, for a supervisor (roslaunch
        respawn, systemd) to start it again on the new master."""
        start_master_watch(self._on_master_lost, lambda text: self._warn("master", text))

    def _on_master_lost(self, reason: str) -> None:
        rospy.logfatal("planner_node: %s: robot stopped, goal aborted, exiting", reason)
        with self._lock:
            self.master_lost = reason
            self._new_costmap.notify_all()
        self._publish_zero()
        deadline = time.monotonic() + 2.0
        while self.server.is_active() and time.monotonic() < deadline:
            time.sleep(0.02)  # the goal loop aborts the goal with the reason
        self._publish_zero()
        rospy.signal_shutdown(reason)

    # --- inputs ------------------------------------------------------------------------------

    def _subscribe_costmap(self):
        return rospy.Subscriber(
            self.cfg.costmap_topic,
            OccupancyGrid,
            self._on_costmap,
            queue_size=1,
            buff_size=2**24,
            tcp_nodelay=True,
        )

    def _on_costmap(self, msg: OccupancyGrid) -> None:
        try:
            grid = ros_grid.grid_from_msg(msg)
        except ros_grid.GridError as err:
            # Dropped, never kept: the last valid grid stays, and the staleness guard decides
            # (its stamp no longer advances). The updates that follow belong to the grid we
            # could not read, so they wait for the next full one.
            self._drop("costmap", f"costmap rejected, the last valid one kept: {err}")
            return
        with self._lock:
            self._grid = grid
            self._await_full_grid = False
            self._new_costmap.notify_all()

    def _on_costmap_update(self, msg) -> None:
        with self._lock:
            if self._grid is None or self._await_full_grid:
                return
            try:
                self._grid = ros_grid.apply_update(self._grid, msg)
                self._new_costmap.notify_all()
                return
            except ros_grid.GridError as err:
                reason = str(err)
        self._drop("costmap_updates", f"costmap update rejected, the last grid kept: {reason}")

    def _drop(self, name: str, text: str) -> None:
        """Count and log one malformed message; a grid input then waits for a full grid."""
        with self._lock:
            self.dropped[name] = self.dropped.get(name, 0) + 1
            count = self.dropped[name]
            ask = name.startswith("costmap") and not self._resubscribing
            if name.startswith("costmap"):
                self._await_full_grid = True
            if ask:
                self._resubscribing = True
        self._warn("drop:" + name, f"{text} ({count} dropped on {name} so far)")
        if ask:
            # costmap_2d sends its full grid to every new subscriber: subscribe again to get
            # one (off this callback's thread; the old subscription must go first).
            threading.Thread(target=self._resubscribe_costmap, daemon=True).start()

    def _resubscribe_costmap(self) -> None:
        try:
            self._costmap_sub.unregister()
            self._costmap_sub = self._subscribe_costmap()
        finally:
            with self._lock:
                self._resubscribing = False

    def _on_clock(self, msg: Clock) -> None:
        jump = self._clock.observe(msg.clock.to_sec(), time.monotonic())
        if jump is not None:
            self._on_time_jump(jump)

    def _on_time_jump(self, jump: float) -> None:
        """ROS time went back (a simulator restart, a looping bag): what was heard before is
        from another run. tf and the inputs start afresh; the action server carries on."""
        rospy.logwarn(
            "planner_node: time jumped back %.2f s: tf buffer, costmap and inputs reset, "
            "the current goal goes on",
            -jump,
        )
        self.tf_buffer.clear()
        with self._lock:
            self._grid, self._odom, self._scan = None, None, None
            self._await_full_grid = False
            if self._external_plan is not None:
                frame, points, _ = self._external_plan
                self._external_plan = (frame, points, None)  # any new plan is newer
            self._time_shift += jump
        self.core.stop(["time jumped back"])
        rebase_action_server(self.server.action_server)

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
        stamp = msg.header.stamp.to_sec()
        if not msg.poses:
            # nav_core's convention: an empty plan is the global planner saying "no path".
            with self._lock:
                self._external_plan = None
                self._plan_withdrawn = True
            self._warn("plan_empty", f"empty plan on {self.cfg.plan_topic}: no path to follow")
            return
        points = np.array([[p.pose.position.x, p.pose.position.y] for p in msg.poses])
        if not np.all(np.isfinite(points)):
            self._drop("plan", "external plan rejected: non-finite poses")
            return
        with self._lock:
            held = self._external_plan
            if held is not None and held[2] is not None and stamp and stamp < held[2]:
                older = held[2] - stamp
                reason = f"external plan stamped {older:.3f} s before the one held: out of order"
            else:
                reason = ""
                self._external_plan = (msg.header.frame_id, points, stamp if stamp else None)
                self._plan_withdrawn = False
        if reason:
            self._drop("plan", f"{reason}, dropped")

    def _on_simple_goal(self, msg: PoseStamped) -> None:
        # move_base wraps move_base_simple/goal into an action goal the same way.
        self._goal_client.send_goal(MoveBaseGoal(target_pose=msg))

    def _input_fault(self) -> Optional[str]:
        """Why no input can be trusted this cycle, whatever the stamps say, or None: the sim
        clock stopped (wall time), or the publisher of an input is gone (a crashed node: its
        last message would stay 'fresh' for a whole timeout), or the master lost this node."""
        if self.master_lost:
            return self.master_lost
        if self._sim_time:
            if _links(self._clock_sub) == 0:
                return "no /clock publisher connected (simulator gone?)"
            reason = self._clock.stalled(time.monotonic())
            if reason:
                return reason
        if not self._resubscribing and _links(self._costmap_sub) == 0:
            return f"no publisher connected on {self.cfg.costmap_topic}"
        if _links(self._odom_sub) == 0:
            return "no publisher connected on odom"
        if self._scan_sub is not None and _links(self._scan_sub) == 0:
            return f"no publisher connected on {self.cfg.scan_topic}"
        return None

    # --- helpers -----------------------------------------------------------------------------

    def _warn(self, key: str, text: str, period: float = 5.0) -> None:
        now = time.monotonic()
        if now - self._throttle.get(key, -math.inf) >= period:
            self._throttle[key] = now
            rospy.logwarn(text)

    def _publish_zero(self) -> None:
        self._send_command((0.0, 0.0))

    def _publish_shutdown_zero(self) -> None:
        """The shutdown hook: a zero twist that is on the wire when rospy closes the topics
        (the control loop's publisher only queues; ros_time.publish_and_flush)."""
        with self._cmd_lock:
            if not publish_and_flush(self.cmd_pub, Twist(), timeout=0.5):
                rospy.logwarn(
                    "planner_node: the shutdown zero twist was not written to every cmd_vel "
                    "subscriber within 0.5 s"
                )

    def _send_command(self, command: Tuple[float, float]) -> None:
        """Every cmd_vel goes out here. Once shutdown is requested only zero does: the
        shutdown hook's zero twist must be the last word, and a control cycle still
        computing when shutdown began could otherwise publish its command after it."""
        with self._cmd_lock:
            twist = Twist()
            if not rospy.core.is_shutdown_requested():
                twist.linear.x, twist.angular.z = command
            self.cmd_pub.publish(twist)

    def _lookup(
        self, target: str, source: str, timeout: float = 0.05
    ) -> Tuple[Tuple[float, float, float], float]:
        """((x, y, yaw) of `source` in `target`, stamp of the newest transform); tf2 errors.

        Waits up to `timeout` seconds of *wall* time: tf2's own wait runs on ROS time, which
        never ends when the sim clock has stopped."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                transform = self.tf_buffer.lookup_transform_core(target, source, self._latest)
                break
            except ValueError as err:  # a frame name tf2 cannot take (an embedded NUL)
                raise tf2_ros.InvalidArgumentException(
                    f"frame {source!r} or {target!r}: {err}"
                ) from None
            except tf2_ros.TransformException:
                if time.monotonic() >= deadline or rospy.is_shutdown():
                    raise
                time.sleep(0.005)
        return transform_to_pose2d(transform), transform.header.stamp.to_sec()

    def _plan(
        self, goal_xy: Tuple[float, float], start_xy: Optional[Tuple[float, float]] = None
    ) -> np.ndarray:
        """A global plan in the global frame from the robot (or `start_xy`) to the goal
        (GoalRejected)."""
        cfg = self.cfg
        if start_xy is not None:
            rx, ry = start_xy
        else:
            try:
                # At start-up tf may still be filling: give it a moment before rejecting.
                (rx, ry, _), _ = self._lookup(cfg.global_frame, cfg.robot_base_frame, timeout=2.0)
            except tf2_ros.TransformException as err:
                raise GoalRejected(f"no robot pose in {cfg.global_frame}: {err}") from None
        with self._lock:
            static_map, external, grid = self._static_map, self._external_plan, self._grid
        if cfg.use_external_plan:
            self._check_goal_free(goal_xy, static_map, grid)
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
        start = (rx, ry)
        free = nearest_free_point(
            static_map.data,
            static_map.resolution,
            static_map.origin,
            start,
            cfg.robot_radius,
            allow_unknown=cfg.allow_unknown,
        )
        if free is not None and free != start:
            # Touching an obstacle (inside the inflated region): plan from the nearest free
            # cell, as move_base does; the stop zone lets the robot move away to it.
            self._warn("start", f"start ({rx:.2f}, {ry:.2f}) is in contact: planning from {free}")
        try:
            path = plan_path(
                static_map.data,
                static_map.resolution,
                static_map.origin,
                free if free is not None else start,
                goal_xy,
                cfg.robot_radius,
                allow_unknown=cfg.allow_unknown,
            )
        except PlanningError as err:
            raise GoalRejected(str(err)) from None
        if free is not None and free != start:
            path = np.vstack([np.asarray([start], dtype=np.float64), path])
        return path

    def _check_goal_free(self, goal_xy, static_map, grid) -> None:
        """GoalRejected when the goal lies in an obstacle of the static map (inflated by the
        robot radius, as the A* planner checks) or on a lethal or inscribed costmap cell: an
        external plan does not make such a goal reachable."""
        cfg = self.cfg
        if static_map is not None and (
            not static_map.frame_id or static_map.frame_id == cfg.global_frame
        ):
            occupied = 65  # global_planner's occupied threshold
            if disc_blocked(
                static_map.data,
                static_map.resolution,
                static_map.origin,
                goal_xy,
                cfg.robot_radius,
                occupied,
            ):
                raise GoalRejected(
                    f"goal ({goal_xy[0]:.2f}, {goal_xy[1]:.2f}) is inside an obstacle of the "
                    f"map (inflated by robot radius {cfg.robot_radius:.2f})"
                )
        if grid is not None:
            try:
                to_local, _ = self._lookup(grid.frame_id, cfg.global_frame)
            except tf2_ros.TransformException:
                return
            local = transform_path(np.asarray([goal_xy], dtype=np.float64), to_local)[0]
            if disc_blocked(grid.data, grid.resolution, grid.origin, local, 0.0, 99):
                raise GoalRejected(
                    f"goal ({goal_xy[0]:.2f}, {goal_xy[1]:.2f}) is inside an obstacle of the "
                    "local costmap"
                )

    def _goal_in_global_frame(self, pose: PoseStamped) -> Tuple[float, float]:
        x, y, _ = self._pose_in_global_frame(pose)
        return (x, y)

    def _pose_in_global_frame(self, pose: PoseStamped) -> Tuple[float, float, float]:
        """(x, y, yaw) of a checked goal pose in the global frame (GoalRejected)."""
        check_goal_pose(pose)
        x, y = pose.pose.position.x, pose.pose.position.y
        q = pose.pose.orientation
        heading = 2.0 * math.atan2(q.z, q.w)
        if pose.header.frame_id.lstrip("/") == self.cfg.global_frame:
            return (x, y, heading)
        try:
            (tx, ty, yaw), _ = self._lookup(self.cfg.global_frame, pose.header.frame_id.lstrip("/"))
        except tf2_ros.TransformException as err:
            raise GoalRejected(f"goal frame {pose.header.frame_id!r} is unknown: {err}") from None
        c, s = math.cos(yaw), math.sin(yaw)
        return (tx + c * x - s * y, ty + s * x + c * y, heading + yaw)

    # --- move_base's services and topics ----------------------------------------------------

    def _path_msg(self, path: np.ndarray) -> Path:
        msg = Path()
        msg.header.frame_id = self.cfg.global_frame
        msg.header.stamp = rospy.Time.now()
        for x, y in path:
            pose = PoseStamped()
            pose.header = msg.header
            pose.pose.position.x, pose.pose.position.y = float(x), float(y)
            pose.pose.orientation.w = 1.0
            msg.poses.append(pose)
        return msg

    def _on_make_plan(self, req):
        """move_base's make_plan (nav_msgs/GetPlan): a plan without driving it; an empty plan
        when there is none (the reason is logged). An empty start frame means the robot."""
        from nav_msgs.srv import GetPlanResponse

        try:
            goal = self._goal_in_global_frame(req.goal)
            start = None
            if req.start.header.frame_id:
                start = self._goal_in_global_frame(req.start)
            return GetPlanResponse(plan=self._path_msg(self._plan(goal, start)))
        except GoalRejected as err:
            rospy.logwarn("make_plan: no plan: %s", err)
            empty = Path()
            empty.header.frame_id, empty.header.stamp = self.cfg.global_frame, rospy.Time.now()
            return GetPlanResponse(plan=empty)

    def _on_clear_costmaps(self, _req):
        """move_base's clear_costmaps: the local costmap forgets its obstacles (its own
        service) and this node waits for the cleared grid."""
        from std_srvs.srv import Empty, EmptyResponse

        name = self.cfg.clear_costmap_service
        try:
            rospy.ServiceProxy(name, Empty)()
        except (rospy.ServiceException, rospy.ROSException) as err:
            raise rospy.ServiceException(f"clearing the costmap through {name}: {err}") from None
        with self._lock:
            self._await_full_grid = True  # the cleared grid comes whole with the next scan
        return EmptyResponse()

    def _publish_current_goal(self, goal_pose: Tuple[float, float, float]) -> None:
        msg = PoseStamped()
        msg.header.frame_id, msg.header.stamp = self.cfg.global_frame, rospy.Time.now()
        msg.pose.position.x, msg.pose.position.y = goal_pose[0], goal_pose[1]
        msg.pose.orientation.z = math.sin(goal_pose[2] / 2.0)
        msg.pose.orientation.w = math.cos(goal_pose[2] / 2.0)
        self.current_goal_pub.publish(msg)

    # --- the goal loop ---------------------------------------------------------------------

    def _execute(self, goal: MoveBaseGoal) -> None:
        try:
            self._run_goal(goal)
        except Exception as exc:  # a bug must stop the robot and end the goal, not hang it
            self._publish_zero()
            rospy.logerr("planner_node: goal loop error: %s: %s", type(exc).__name__, exc)
            if self.server.is_active():
                self.server.set_aborted(
                    MoveBaseResult(), f"planner error: {type(exc).__name__}: {exc}"
                )

    def _run_goal(self, goal: MoveBaseGoal) -> None:
        result = MoveBaseResult()
        try:
            goal_pose = self._pose_in_global_frame(goal.target_pose)
            goal_xy = goal_pose[:2]
            path = self._plan(goal_xy)
        except GoalRejected as err:
            self._publish_zero()
            rospy.logwarn("goal rejected: %s", err)
            self.server.set_aborted(result, f"goal rejected: {err}")
            return
        self._publish_current_goal(goal_pose)
        self._published_plan = None  # a new goal always gets its plan published
        self._publish_path(path)
        self.core.reset(goal_xy, path)
        now = rospy.get_time()
        with self._cfg_lock:
            monitor = goal_monitor(self.cfg, goal_xy, now, goal_yaw=goal_pose[2])
            replan = ReplanSchedule(self.cfg.planner_frequency, now)
            self._recovery = GoalRecovery(self.recovery_cfg, self.period)
            self._monitor, self._replan = monitor, replan
        with self._lock:
            self._time_shift = 0.0
        rospy.loginfo("new goal (%.2f, %.2f) in %s", goal_xy[0], goal_xy[1], self.cfg.global_frame)
        while not rospy.is_shutdown():
            if self.master_lost:
                self._publish_zero()
                self.server.set_aborted(result, self.master_lost)
                return
            if self.server.is_preempt_requested():
                self._publish_zero()
                self.server.set_preempted(result, "preempted by a new goal or a cancel")
                return
            now = rospy.get_time()
            with self._lock:
                shift, self._time_shift = self._time_shift, 0.0
                withdrawn = self.cfg.use_external_plan and self._plan_withdrawn
            if shift:
                # The clock jumped back: the goal's elapsed time and patience stay counted.
                monitor.shift_time(shift)
                replan.shift_time(shift)
            if withdrawn:
                self._publish_zero()
                reason = f"the global planner sent an empty plan on {self.cfg.plan_topic}"
                rospy.logwarn("goal aborted: %s", reason)
                self.server.set_aborted(result, reason)
                return
            status, robot_pose = self._cycle(path, monitor, now)
            if robot_pose is not None:
                feedback = MoveBaseFeedback()
                feedback.base_position.header.frame_id = self.cfg.global_frame
                feedback.base_position.header.stamp = rospy.Time.from_sec(now)
                feedback.base_position.pose.position.x = robot_pose[0]
                feedback.base_position.pose.position.y = robot_pose[1]
                feedback.base_position.pose.orientation.z = math.sin(robot_pose[2] / 2.0)
                feedback.base_position.pose.orientation.w = math.cos(robot_pose[2] / 2.0)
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
            self._wait_for_next_cycle(now)
        self._publish_zero()
        if self.server.is_active():
            self.server.set_aborted(result, "planner shutting down")

    def _wait_for_next_cycle(self, cycle_start: float) -> None:
        """Until the next cycle is due: one period of ROS time after `cycle_start` (with
        `cycle_on_costmap`, from 0.9 of it on, as soon as a new costmap is there).

        Every wait is bounded in wall time as well, so neither a stopped clock nor a time jump
        holds the loop: with the clock stopped (or its publisher gone) a cycle still runs each
        period of wall time, and that cycle sends zero. Never raises on a time jump.
        """
        wall_start = time.monotonic()
        with self._lock:
            stamp = self._grid.stamp if self._grid is not None else None
        fraction = 0.9 if self.cfg.cycle_on_costmap else 1.0
        due = cycle_start + fraction * self.period
        while not rospy.is_shutdown() and not self.server.is_preempt_requested():
            now = rospy.get_time()
            if now >= due or now < cycle_start - 1e-3:
                break
            if time.monotonic() - wall_start >= self.period and self._input_fault():
                return
            time.sleep(0.002)
        if not self.cfg.cycle_on_costmap:
            return
        deadline = time.monotonic() + self.period
        with self._lock:
            # Wall-clock wait, bounded: a costmap that never comes still gives a cycle (which
            # then sees the stale input and sends zero); a publisher that vanishes, at once.
            while (self._grid.stamp if self._grid is not None else None) == stamp:
                left = deadline - time.monotonic()
                if left <= 0.0 or self._input_fault():
                    break
                self._new_costmap.wait(timeout=min(left, 0.02))

    def _cycle(self, path_global: np.ndarray, monitor: GoalMonitor, now: float):
        """One control cycle; publishes cmd_vel. Returns (goal status, robot (x, y, yaw) in the
        global frame, or None when unknown)."""
        cfg = self.cfg
        t0 = time.perf_counter()
        fault = self._input_fault()
        if fault:
            # Throttled per kind of fault: another one (a node dying while the clock stands)
            # is logged at once.
            self._warn("fault:" + fault.split(":")[0], f"{fault}: zero twist")
            self.core.stop([fault])
            self._publish_zero()
            stalled = self._clock.stalled_for(time.monotonic()) if self._sim_time else 0.0
            if stalled > cfg.controller_patience:
                # Patience runs on wall time while the ROS clock stands still.
                monitor.reason = f"no progress: {fault} for {stalled:.1f} s"
                return GoalStatus.ABORTED, None
            return monitor.check_time(now), None
        with self._lock:
            grid, odom, scan_msg = self._grid, self._odom, self._scan
        if grid is None or odom is None:
            missing = "costmap" if grid is None else "odom"
            self._warn("missing", f"no valid {missing} yet: zero twist")
            self.core.stop([f"no {missing}"])
            self._publish_zero()
            return monitor.check_time(now), None
        try:
            robot_local, tf_stamp = self._lookup(grid.frame_id, cfg.robot_base_frame)
            global_to_local, _ = self._lookup(grid.frame_id, cfg.global_frame)
            # Two lookups per cycle: the robot in the global frame follows from these.
            robot_global = compose(invert(global_to_local), robot_local)
        except tf2_ros.TransformException as err:
            self._warn("tf", f"tf lookup failed: {err}: zero twist")
            self.core.stop(["tf"])
            self._publish_zero()
            return monitor.check_time(now), None
        status = monitor.update(now, robot_global[:2], robot_global[2])
        status = self._recovery.gate(status, monitor, now, robot_global[:2])
        if self._recovery.started:
            rospy.logwarn("recovery: %s (%s)", self._recovery.started, self._recovery.why)
        if status != GoalStatus.ACTIVE:
            return status, robot_global
        stamps = {"costmap": grid.stamp, "odom": odom.header.stamp.to_sec()}
        if now - tf_stamp > cfg.transform_tolerance:
            self._warn(
                "tf_old",
                f"transform {grid.frame_id} <- {cfg.robot_base_frame} is "
                f"{now - tf_stamp:.2f} s old (> {cfg.transform_tolerance} s): zero twist",
            )
            self.core.stop(["tf too old"])
            self._publish_zero()
            return status, robot_global
        path_local = self._plan_in(path_global, global_to_local)
        scan = None
        if self.core.needs_scan:
            scan, scan_stamp = self._scan_in(scan_msg, grid.frame_id)
            stamps["scan"] = scan_stamp
        if self._recovery.active:
            self._recovery_cycle(grid, robot_local, monitor, now, stamps, t0)
            return status, robot_global
        if monitor.xy_reached:
            self._turn_to_goal_yaw(grid, robot_local, monitor, now, stamps)
            return status, robot_global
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
        self._send_command(decision.command)
        self._recovery.note_command(decision.command)
        # The command is out: everything below (logs, statistics, visualisation) comes after
        # it and is not part of the measured compute time.
        compute_ms = 1e3 * (time.perf_counter() - t0)
        if decision.reasons:
            self._warn("safety", "command zeroed: " + "; ".join(decision.reasons))
        self.stats_pub.publish(Float64MultiArray(data=[compute_ms, now - grid.stamp]))
        self._publish_debug(decision, grid.frame_id, robot_local)
        return status, robot_global

    # --- recovery ------------------------------------------------------------------------------

    def _recovery_cycle(self, grid, robot_local, monitor, now, stamps, t0) -> None:
        view = CostmapView(grid.data, grid.resolution, tuple(grid.origin), tuple(robot_local))
        step, reasons = self._recovery.cycle(self.core.safety, view, now, stamps, monitor)
        self._send_command(step.command)
        if reasons:
            self._warn("safety", "recovery paused, command zeroed: " + "; ".join(reasons))
        if step.clear_costmap:
            self._clear_costmap()
        if step.done:
            (rospy.logwarn if step.failed else rospy.loginfo)("recovery done: %s", step.note)
        compute_ms = 1e3 * (time.perf_counter() - t0)
        self.stats_pub.publish(Float64MultiArray(data=[compute_ms, now - grid.stamp]))

    def _turn_to_goal_yaw(self, grid, robot_local, monitor, now, stamps) -> None:
        """At the goal's position: turn in place to its heading (~yaw_goal_tolerance),
        through the staleness guard and the stop zone."""
        safety = self.core.safety
        safety.reset()
        command = (0.0, turn_to_yaw(monitor.yaw_error, self.cfg.max_w))
        reason = safety.staleness.check(now, stamps)
        if reason is None and self.cfg.stop_zone:
            view = CostmapView(grid.data, grid.resolution, tuple(grid.origin), tuple(robot_local))
            reason = safety.stop_zone.check(view, command)
        if reason:
            self._warn("safety", f"turn to the goal's heading zeroed: {reason}")
            command = (0.0, 0.0)
        self._send_command(command)

    def _clear_costmap(self) -> None:
        """Ask the local costmap to forget its obstacles (off the control thread)."""
        name = self.cfg.clear_costmap_service

        def call() -> None:
            from std_srvs.srv import Empty

            try:
                rospy.ServiceProxy(name, Empty)()
            except (rospy.ServiceException, rospy.ROSException) as err:
                self._warn("clear", f"clearing the costmap through {name} failed: {err}")

        threading.Thread(target=call, daemon=True).start()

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
        self.plan_pub.publish(self._path_msg(path))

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
    # Parameters this node writes itself on start-up (a restart finds them set); the
    # reconfigurable ones it writes are its own parameters, read as such.
    for own in ("model_trained", "restore_defaults"):
        params.pop(own, None)
    cfg, notes = load_config(params)
    for note in notes:
        rospy.loginfo("planner_node: %s", note)
    return cfg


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
    return 1 if node.master_lost else 0
