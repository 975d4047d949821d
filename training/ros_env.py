"""The ROS bridge env: training through the very topics and services the robot uses.

`RosBridgeNavEnv` drives a lock-step `sim_node` and a `costmap_node` in one namespace: it
calls the sim's `~reset` and `~step` (the command travels inside the step request, so there
is no topic/service race), then waits for the costmap (full grid or update) and the odometry
stamped with that step's sim time, and builds the observation with the planner's own
`ObservationBuilder` from what arrived. Reward and termination come from `NavTask` over the
sim's ground truth, exactly as in `InProcessNavEnv`.

The env starts the two nodes itself (`RosWorld.start`) or attaches to ones already running
in `namespace` on the current master. rospy is initialised once per process
(`ensure_rospy`); several envs in one process use several namespaces. `ros_master()` gives
the env a master: the one at a given URI, or a private rosmaster it starts and stops.

Classical baselines read the same things a robot's planner would: `last_scan()` (the step's
LaserScan, placed with the laser's tf_static mount), `costmap_view()` (the step's costmap),
`robot_pose()` and `robot_velocity()` (the step's odometry), as `InProcessNavEnv` offers them.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Tuple

from box2d_sim.pose2d import pose2d_from_pose, pose2d_from_transform
from training.envs import (
    NavEnvBase,
    NavEnvConfig,
    episode_family,
    global_path,
    obs_dict,
    task_options,
)

__all__ = ["RosBridgeNavEnv", "RosWorld", "ensure_rospy", "ros_master", "unwired_topics"]


def ensure_rospy(name: str = "ros_bridge_env"):
    import rospy

    if not rospy.core.is_initialized():
        rospy.init_node(name, anonymous=True, disable_signals=True)
    return rospy


def _pose_of(odom) -> Tuple[float, float, float]:
    return pose2d_from_pose(odom.pose.pose)


@contextlib.contextmanager
def _shielded() -> Iterator[None]:
    """Ctrl-C / SIGTERM wait while the body runs: a second Ctrl-C must not cut a teardown
    short and leave nodes running. Only the main thread can change signal handlers."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: List[int] = []
    signals = (signal.SIGINT, signal.SIGTERM)

    def hold(signum, _frame):
        pending.append(signum)

    previous = {sig: signal.signal(sig, hold) for sig in signals}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if pending:
        signal.raise_signal(pending[0])


@contextlib.contextmanager
def ros_master(
    uri: Optional[str] = None, log_dir: Optional[Path] = None, timeout: float = 20.0
) -> Iterator[str]:
    """A ROS master for `RosBridgeNavEnv`; yields its URI.

    With `uri`, that master must answer. Without, a private `rosmaster --core` on a free port
    is started (logs under `log_dir`) and stopped on exit, Ctrl-C included. This process's
    ROS_MASTER_URI points at the master inside the block, so the nodes the env starts and
    rospy use it. rospy can be initialised only once per process and keeps its master: once
    it runs, only that master can be used.
    """
    import rosgraph
    import rospy

    from drl_local_planner.processes import ProcessGroup, free_port, wait_for_master

    keys = ("ROS_MASTER_URI", "ROS_IP", "ROS_LOG_DIR")
    saved = {key: os.environ.get(key) for key in keys}
    if rospy.core.is_shutdown_requested() or rospy.core.is_shutdown():
        raise RuntimeError("rospy was shut down in this process; it cannot start again")
    if rospy.core.is_initialized():
        # rospy read ROS_MASTER_URI at init_node; it talks to no other master.
        current = rosgraph.get_master_uri()
        if uri is not None and uri.rstrip("/") != current.rstrip("/"):
            raise RuntimeError(
                f"rospy already runs in this process on master {current}; cannot use {uri}"
            )
        uri = current
    group: Optional[ProcessGroup] = None
    try:
        if uri is None:
            log_dir = log_dir or Path("output") / "ros_env_logs"
            uri = f"http://127.0.0.1:{free_port()}/"
            env = dict(os.environ, ROS_MASTER_URI=uri, ROS_LOG_DIR=str(log_dir / "ros_logs"))
            if not env.get("ROS_IP") and not env.get("ROS_HOSTNAME"):
                env["ROS_IP"] = "127.0.0.1"  # a private master: everything on loopback
            group = ProcessGroup(log_dir, env)
            port = uri.rsplit(":", 1)[1].strip("/")
            master = group.start("rosmaster", ["rosmaster", "--core", "-p", port])
            wait_for_master(uri, master, timeout)
            os.environ.update({key: env[key] for key in keys if key in env})
        else:
            wait_for_master(uri, None, min(timeout, 3.0))
            os.environ["ROS_MASTER_URI"] = uri
        yield uri
    finally:
        if group is not None:
            with _shielded():
                if rospy.core.is_initialized():
                    # rospy was started on this master (it was not running before): let it
                    # unregister while the master still answers.
                    rospy.signal_shutdown("the evaluation's ROS master is stopping")
                group.stop_all()
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


class RosWorld:
    """A lock-step sim_node + costmap_node pair in one namespace, started with rosrun."""

    def __init__(
        self,
        namespace: str,
        sim_params: Dict[str, Any],
        costmap_params: Dict[str, Any],
        log_dir: Path,
    ) -> None:
        from drl_local_planner.processes import ProcessGroup

        self.namespace = namespace.rstrip("/")
        env = dict(os.environ)
        env["ROS_NAMESPACE"] = self.namespace
        self.group = ProcessGroup(log_dir, env)
        params = [f"_{k}:={_rosparam(v)}" for k, v in sim_params.items()]
        ns = self.namespace
        remap = [f"/tf:={ns}/tf", f"/tf_static:={ns}/tf_static", f"/clock:={ns}/clock"]
        self.group.start(
            f"sim{ns.replace('/', '_')}",
            ["rosrun", "box2d_sim", "sim_node", "_mode:=lockstep", *params],
        )
        costmap = [f"_{k}:={_rosparam(v)}" for k, v in costmap_params.items()]
        self.group.start(
            f"costmap{ns.replace('/', '_')}",
            ["rosrun", "drl_local_planner", "costmap_node", *remap, *costmap],
        )

    def stop(self) -> None:
        with _shielded():
            self.group.stop_all()

    def check_alive(self) -> None:
        """RuntimeError with the log tail of a node that has exited."""
        dead = self.group.dead()
        if dead:
            p = dead[0]
            raise RuntimeError(
                f"{p.name} exited with code {p.returncode()}; log {p.log_path}:\n{p.log_tail()}"
            )


def _task_request(task: Dict[str, Any]) -> Dict[str, Any]:
    """The Reset request fields of a fixed start / goal (box2d_sim/srv/Reset.srv)."""
    from geometry_msgs.msg import Pose2D

    fields: Dict[str, Any] = {}
    if task.get("start") is not None:
        x, y, theta = (float(v) for v in task["start"])
        fields.update(use_start=True, start_pose=Pose2D(x=x, y=y, theta=theta))
    if task.get("goal") is not None:
        x, y = (float(v) for v in task["goal"][:2])
        fields.update(use_goal=True, goal_pose=Pose2D(x=x, y=y, theta=0.0))
    return fields


def _rosparam(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def unwired_topics(caller_id: str, publisher: str, subscriber: str) -> List[str]:
    """Topics `publisher` publishes and `subscriber` subscribes to (both registered with the
    master) over which the two are not yet connected; ["(not registered)"] before both are."""
    import xmlrpc.client

    import rosgraph

    master = rosgraph.Master(caller_id)
    try:
        publications, subscriptions, _ = master.getSystemState()
        uri = master.lookupNode(publisher)
        _, _, bus = xmlrpc.client.ServerProxy(uri).getBusInfo(caller_id)
    except (OSError, rosgraph.MasterError, xmlrpc.client.Error):
        return ["(not registered)"]
    published = {topic for topic, nodes in publications if publisher in nodes}
    wanted = {topic for topic, nodes in subscriptions if subscriber in nodes} & published
    if not wanted:
        return ["(not registered)"]
    # A publisher's connection row: [id, subscriber's caller_id, direction, transport, topic, ...]
    connected = {row[4] for row in bus if len(row) > 4 and row[1] == subscriber}
    return sorted(wanted - connected)


class _Latest:
    """Messages of one topic, kept by stamp, with a condition to wait on."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.by_stamp: Dict[int, Any] = {}
        self.count = 0

    def put(self, stamp_ns: int, msg) -> None:
        with self.cond:
            self.by_stamp[stamp_ns] = msg
            self.count += 1
            if len(self.by_stamp) > 64:
                for key in sorted(self.by_stamp)[:-32]:
                    del self.by_stamp[key]
            self.cond.notify_all()

    def wait(self, stamp_ns: int, timeout: float, what: str):
        with self.cond:
            if not self.cond.wait_for(lambda: stamp_ns in self.by_stamp, timeout=timeout):
                raise TimeoutError(f"no {what} stamped {stamp_ns * 1e-9:.3f} s within {timeout} s")
            return self.by_stamp[stamp_ns]

    def clear(self) -> None:
        with self.cond:
            self.by_stamp.clear()


class RosBridgeNavEnv(NavEnvBase):
    """Same spaces, reward and observation function as InProcessNavEnv, over ROS."""

    def __init__(
        self,
        namespace: str,
        config: Optional[NavEnvConfig] = None,
        start_world: bool = True,
        log_dir: Optional[Path] = None,
        timeout: float = 10.0,
    ) -> None:
        super().__init__(config)
        if self.cfg.stop_zone:
            raise ValueError("env.stop_zone: only the in-process transport trains through it")
        self.timeout = timeout
        self.namespace = namespace.rstrip("/")
        self.world: Optional[RosWorld] = None
        if start_world:
            log_dir = log_dir or Path("output") / "ros_env_logs"
            log_dir.mkdir(parents=True, exist_ok=True)
            self.world = RosWorld(
                self.namespace, dict(self.cfg.sim), dict(self.cfg.costmap), log_dir
            )
        self._stamp_ns: Optional[int] = None
        self._pose: Tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._velocity: Tuple[float, float] = (0.0, 0.0)
        self._grid_now = None
        try:
            self._connect()
        except BaseException:
            # Nodes started for this env must not outlive a failed (or interrupted) start.
            self.close()
            raise

    # --- ROS plumbing -------------------------------------------------------------------------

    def _connect(self) -> None:
        from map_msgs.msg import OccupancyGridUpdate
        from nav_msgs.msg import OccupancyGrid, Odometry
        from sensor_msgs.msg import LaserScan
        from tf2_msgs.msg import TFMessage

        from box2d_sim.srv import Reset, Step
        from drl_local_planner import ros_grid

        self._ros_grid = ros_grid
        rospy = ensure_rospy()
        ns = self.namespace
        deadline = time.monotonic() + 60.0
        for name in (f"{ns}/sim/reset", f"{ns}/sim/step", f"{ns}/costmap/clear_costmaps"):
            self._wait_for_service(rospy, name, deadline)
        from std_srvs.srv import Empty

        self._clear_srv = rospy.ServiceProxy(f"{ns}/costmap/clear_costmaps", Empty, persistent=True)
        self._reset_srv = rospy.ServiceProxy(f"{ns}/sim/reset", Reset, persistent=True)
        self._step_srv = rospy.ServiceProxy(f"{ns}/sim/step", Step, persistent=True)
        self._grid_lock = threading.Lock()
        self._grid = None
        self._grids = _Latest()
        self._odoms = _Latest()
        self._scans = _Latest()
        self._maps: List = []
        self._map_cond = threading.Condition()
        self._mounts: Dict[str, Tuple[float, float, float]] = {}
        self._mount_cond = threading.Condition()
        big = 2**24
        topic = f"{ns}/move_base/local_costmap/costmap"
        self._subs = [
            rospy.Subscriber(
                topic, OccupancyGrid, self._on_grid, queue_size=10, buff_size=big, tcp_nodelay=True
            ),
            rospy.Subscriber(
                topic + "_updates",
                OccupancyGridUpdate,
                self._on_update,
                queue_size=10,
                buff_size=big,
                tcp_nodelay=True,
            ),
            rospy.Subscriber(
                f"{ns}/odom", Odometry, self._on_odom, queue_size=10, tcp_nodelay=True
            ),
            rospy.Subscriber(f"{ns}/map", OccupancyGrid, self._on_map, queue_size=2, buff_size=big),
            rospy.Subscriber(
                f"{ns}/scan", LaserScan, self._on_scan, queue_size=10, tcp_nodelay=True
            ),
            rospy.Subscriber(f"{ns}/tf_static", TFMessage, self._on_tf_static, queue_size=10),
        ]
        while not all(s.get_num_connections() for s in self._subs):
            if self.world is not None:
                self.world.check_alive()
            if time.monotonic() > deadline:
                raise TimeoutError(f"sim/costmap topics in {ns} did not connect")
            time.sleep(0.05)
        if self.world is not None:
            self._wait_for_wiring(rospy, f"{ns}/sim", f"{ns}/costmap", deadline)

    def _wait_for_wiring(self, rospy, publisher: str, subscriber: str, deadline: float) -> None:
        """Until `subscriber` is connected to every topic of `publisher` it subscribes to.

        The bridge's own connections say nothing about costmap_node's: a reset scan (or tf)
        published before costmap_node has connected is lost, and the costmap stamped with it
        never comes. Asks the publishing node itself (getBusInfo, as `rosnode info` does).
        """
        while True:
            missing = unwired_topics(rospy.get_name(), publisher, subscriber)
            if not missing:
                return
            self.world.check_alive()
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"{subscriber} is not connected to {publisher}'s {', '.join(missing)}"
                )
            time.sleep(0.05)

    def _wait_for_service(self, rospy, name: str, deadline: float) -> None:
        # In short slices, so that a node that died at start is reported at once, with its log,
        # rather than after the whole deadline.
        while True:
            try:
                rospy.wait_for_service(name, timeout=1.0)
                return
            except rospy.ROSException:
                if self.world is not None:
                    self.world.check_alive()
                if time.monotonic() > deadline:
                    raise TimeoutError(f"service {name} did not come up") from None

    def _on_grid(self, msg) -> None:
        try:
            grid = self._ros_grid.grid_from_msg(msg)
        except self._ros_grid.GridError:
            return
        with self._grid_lock:
            self._grid = grid
        self._grids.put(msg.header.stamp.to_nsec(), grid)

    def _on_update(self, msg) -> None:
        with self._grid_lock:
            if self._grid is None:
                return
            try:
                self._grid = self._ros_grid.apply_update(self._grid, msg)
            except self._ros_grid.GridError:
                return
            grid = self._grid
        self._grids.put(msg.header.stamp.to_nsec(), grid)

    def _on_odom(self, msg) -> None:
        self._odoms.put(msg.header.stamp.to_nsec(), msg)

    def _on_map(self, msg) -> None:
        with self._map_cond:
            self._maps.append(msg)
            self._map_cond.notify_all()

    def _on_scan(self, msg) -> None:
        self._scans.put(msg.header.stamp.to_nsec(), msg)

    def _on_tf_static(self, msg) -> None:
        with self._mount_cond:
            for t in msg.transforms:
                self._mounts[t.child_frame_id] = pose2d_from_transform(t.transform)
            self._mount_cond.notify_all()

    # --- gym API ----------------------------------------------------------------------------

    def reset(self, *, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None):
        super().reset(seed=seed)
        episode_seed = int(self.np_random.integers(0, 2**31 - 1))
        params = {**self.curriculum, **((options or {}).get("scenario", {}))}
        params["family"] = episode_family(params.get("family"), self.np_random)
        task = task_options(options)
        with self._map_cond:
            maps_before = len(self._maps)
        self._grids.clear()
        self._odoms.clear()
        self._scans.clear()
        with self._grid_lock:
            self._grid = None
        # A new episode is a new world: the costmap forgets the old one first (the in-process
        # env starts a fresh LocalCostmap), then the sim's reset scan fills it.
        self._clear_srv()
        answer = self._reset_srv(
            seed=episode_seed,
            num_static_obstacles=params.get("num_static_obstacles", -1),
            num_moving_obstacles=params.get("num_moving_obstacles", -1),
            min_goal_distance=params.get("min_goal_distance", 0.0),
            max_goal_distance=params.get("max_goal_distance", 0.0),
            arena_size=params.get("arena_size", 0.0),
            family=params.get("family") or "",
            **_task_request(task),
        )
        if not answer.success:
            raise RuntimeError(f"sim reset refused: {answer.message}")
        with self._map_cond:
            if not self._map_cond.wait_for(
                lambda: len(self._maps) > maps_before, timeout=self.timeout
            ):
                raise TimeoutError("no map after reset")
            map_msg = self._maps[-1]
        static = self._ros_grid.grid_from_msg(map_msg)
        start = (answer.start.x, answer.start.y, answer.start.theta)
        goal = (answer.goal.x, answer.goal.y)
        # Plan from the robot's own pose (Box2D keeps float32 positions), as in-process.
        stamp_ns = answer.stamp.to_nsec()
        pose = _pose_of(self._odoms.wait(stamp_ns, self.timeout, "odometry"))
        self._radius = float(self.cfg.costmap.get("robot_radius", 0.2))
        self._static = (static.data, static.resolution, static.origin)
        self.path = global_path(*self._static, pose[:2], goal, self._radius)
        self.builder.reset()
        obs, _ = self._observe(stamp_ns)
        self._pose = pose
        self.task.start(
            pose[:2], goal, task.get("max_steps"), static=self._static, robot_radius=self._radius
        )
        info = {
            "episode_seed": episode_seed,
            "world_id": answer.world_id,
            "start": start,
            "goal": goal,
        }
        return obs_dict(obs), info

    def _observe(self, stamp_ns: int, observe: bool = True):
        grid = self._grids.wait(stamp_ns, self.timeout, "costmap")
        odom = self._odoms.wait(stamp_ns, self.timeout, "odometry")
        pose = _pose_of(odom)
        twist = odom.twist.twist
        velocity = (twist.linear.x, twist.angular.z)
        observation = None
        if observe:
            observation = self.builder.build(
                grid.data, grid.resolution, grid.origin, pose, self.path, velocity
            )
        self._stamp_ns, self._grid_now, self._velocity = stamp_ns, grid, velocity
        return observation, pose

    def step_velocity(self, v: float, w: float, observe: bool = True):
        from geometry_msgs.msg import Twist

        command = Twist()
        command.linear.x, command.angular.z = float(v), float(w)
        answer = self._step_srv(use_command=True, command=command)
        if not answer.success:
            raise RuntimeError(f"sim step refused: {answer.message}")
        obs, _ = self._observe(answer.stamp.to_nsec(), observe)
        pose = (answer.pose.x, answer.pose.y, answer.pose.theta)
        # The step's ground-truth Pose2D carries the yaw exactly (odometry as a quaternion).
        self._pose = pose
        reward, terminated, truncated, facts = self.task.step(
            pose[:2], bool(answer.collision), self.without_progress()
        )
        info = dict(facts, pose=pose, goal=self.task.goal, hit=sorted(answer.hit))
        return (None if obs is None else obs_dict(obs)), reward, terminated, truncated, info

    # --- what a deployed planner reads (as InProcessNavEnv offers it) ------------------------

    def planner_inputs(self):
        from drl_local_planner.local_planner import PlannerInputs

        grid = self._grid_now
        if grid is None or self._stamp_ns is None:
            raise RuntimeError("no costmap yet: reset() first")
        now = self._stamp_ns * 1e-9
        return PlannerInputs(
            grid=grid.data,
            resolution=grid.resolution,
            origin=grid.origin,
            robot_pose=self._pose,
            velocity=self._velocity,
            plan=self.path,
            now=now,
            stamps={"costmap": grid.stamp, "odom": now, "scan": now},
            scan=self.last_scan(),
        )

    def replan(self) -> None:
        self._replanned(self._static, self._pose[:2], self._radius)

    def clear_costmap(self) -> None:
        self._clear_srv()

    def robot_pose(self) -> Tuple[float, float, float]:
        """The robot's pose at the current step (map frame)."""
        return self._pose

    def robot_velocity(self) -> Tuple[float, float]:
        """(v, w) from the current step's odometry."""
        return self._velocity

    def costmap_view(self):
        """(OccupancyGrid values, resolution, origin) of the costmap the current step made."""
        grid = self._grid_now
        if grid is None:
            raise RuntimeError("no costmap yet: reset() first")
        return grid.data, grid.resolution, grid.origin

    def last_scan(self):
        """The current step's scan as a `LaserReading` (ranges, angles, laser pose in the map).

        The scan stamped with the step's time: the costmap of every step is built from it,
        so the sim's lidar must scan at the end of each control period (the shipped model
        does, at 5 Hz for 0.2 s). The laser pose is the step's robot pose composed with the
        laser's mount from tf_static, as the sim places it.
        """
        from box2d_sim.plugins import LaserReading

        if self._stamp_ns is None:
            raise RuntimeError("no scan yet: reset() first")
        msg = self._scans.wait(self._stamp_ns, self.timeout, "scan")
        scan = self._ros_grid.scan_from_msg(msg)
        frame = msg.header.frame_id
        with self._mount_cond:
            if not self._mount_cond.wait_for(lambda: frame in self._mounts, timeout=self.timeout):
                raise TimeoutError(f"no tf_static mount for frame {frame!r}")
            ox, oy, oyaw = self._mounts[frame]
        x, y, yaw = self._pose
        c, s = math.cos(yaw), math.sin(yaw)
        return LaserReading(
            stamp=self._stamp_ns * 1e-9,
            frame=frame,
            angle_min=scan.angle_min,
            angle_increment=scan.angle_increment,
            range_min=scan.range_min,
            range_max=scan.range_max,
            ranges=scan.ranges,
            laser_pose=(x + c * ox - s * oy, y + s * ox + c * oy, yaw + oyaw),
        )

    def close(self) -> None:
        for sub in getattr(self, "_subs", []):
            sub.unregister()
        proxies = ("_reset_srv", "_step_srv", "_clear_srv")
        for proxy in (getattr(self, name, None) for name in proxies):
            if proxy is not None:
                proxy.close()
        if self.world is not None:
            self.world.stop()
            self.world = None
