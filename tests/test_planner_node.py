"""planner_node through a real rosmaster, fed by the test (costmap, odom, tf, map).

The test plays the robot: it publishes tf (map -> odom -> base_link), odometry and a local
costmap in wall time, so every input can be made stale, malformed or random on purpose.
"""

from __future__ import annotations

import io
import math
import threading
import time
import types
from typing import List, Tuple

import numpy as np
import pytest

pytestmark = pytest.mark.ros

from tests.test_sim_node import _wait_for  # noqa: E402


class FakeRobot:
    """Publishes what a robot + costmap_2d would: tf, odom, a 6 x 6 m costmap, a static map."""

    def __init__(
        self,
        rospy,
        ns: str,
        obstacle_ahead: bool = False,
        sim_clock: bool = False,
        updates: bool = False,
        silent: Tuple[str, ...] = (),
        costmap_frame: str = "odom",
        contact: bool = False,
    ) -> None:
        """`sim_clock`: publish `{ns}/clock` and stamp everything with that clock (which runs
        with wall time from 1000 s, can stop and jump back). `updates`: like costmap_2d, a
        full grid to each new subscriber and then only `_updates` (a standing robot).
        `silent`: inputs never published ("costmap", "odom"); `costmap_frame`: the grid's
        frame (one tf does not know makes every lookup fail)."""
        import tf2_ros
        from geometry_msgs.msg import TransformStamped, Twist
        from map_msgs.msg import OccupancyGridUpdate
        from nav_msgs.msg import OccupancyGrid, Odometry
        from rosgraph_msgs.msg import Clock

        self.rospy = rospy
        self.ns = ns
        self.pose = [1.0, 1.0, 0.0]
        self.publish_costmap = "costmap" not in silent
        self.publish_odom = "odom" not in silent
        self.publish_tf = True
        self.publish_clock = sim_clock
        self.costmap_frame = costmap_frame
        self.sim_clock = sim_clock
        self._clock_base = 1000.0 - time.monotonic()
        self._frozen_at = None
        self.costmap_value = 0
        self.obstacle_ahead = obstacle_ahead
        self.contact = contact
        self.updates = updates
        self.cmds: List = []
        self.cmd_times: List[float] = []
        self.tf_pub = rospy.Publisher(f"{ns}/tf", tf2_ros.TFMessage, queue_size=10)
        self.tf_static_pub = rospy.Publisher(
            f"{ns}/tf_static", tf2_ros.TFMessage, queue_size=1, latch=True
        )
        self.odom_pub = rospy.Publisher(f"{ns}/odom", Odometry, queue_size=10)
        robot = self

        class _FullGridOnConnect(rospy.SubscribeListener):
            def peer_subscribe(self, topic_name, topic_publish, peer_publish):
                peer_publish(robot.costmap())

        self.costmap_pub = rospy.Publisher(
            f"{ns}/move_base/local_costmap/costmap",
            OccupancyGrid,
            queue_size=1,
            subscriber_listener=_FullGridOnConnect() if updates else None,
        )
        self.update_pub = rospy.Publisher(
            f"{ns}/move_base/local_costmap/costmap_updates", OccupancyGridUpdate, queue_size=10
        )
        self.clock_pub = rospy.Publisher(f"{ns}/clock", Clock, queue_size=10)
        self.map_pub = rospy.Publisher(f"{ns}/map", OccupancyGrid, queue_size=1, latch=True)
        self.cmd_sub = rospy.Subscriber(f"{ns}/cmd_vel", Twist, self._on_cmd, queue_size=100)
        self._tf_cls = TransformStamped
        self._stop = threading.Event()
        self.publish_static()
        self.map_pub.publish(self.static_map())
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def now(self):
        """The robot's clock: wall time, or the sim clock it publishes."""
        if not self.sim_clock:
            return self.rospy.Time.now()
        if self._frozen_at is not None:
            return self.rospy.Time.from_sec(self._frozen_at)
        return self.rospy.Time.from_sec(self._clock_base + time.monotonic())

    def stop_clock(self) -> None:
        self._frozen_at = self.now().to_sec()

    def jump_back(self, seconds: float) -> None:
        """A simulator restart: the clock starts again `seconds` earlier, tf_static anew."""
        self._clock_base -= seconds
        self.publish_static()

    def publish_static(self) -> None:
        import tf2_ros

        static = self._tf_cls()
        static.header.frame_id, static.child_frame_id = "map", "odom"
        static.header.stamp = self.now()
        static.transform.rotation.w = 1.0
        self.tf_static_pub.publish(tf2_ros.TFMessage(transforms=[static]))

    def _on_cmd(self, msg) -> None:
        self.cmds.append(msg)
        self.cmd_times.append(time.monotonic())

    def static_map(self):
        """10 x 10 m at 0.05 m; a closed box around (8, 8) makes that goal unreachable."""
        from nav_msgs.msg import OccupancyGrid

        grid = np.zeros((200, 200), dtype=np.int8)
        grid[100:110, 60:70] = 100  # a block around (3.25, 5.25)
        grid[150:190, 150] = grid[150:190, 189] = 100
        grid[150, 150:190] = grid[189, 150:190] = 100  # a closed room around (8.5, 8.5)
        msg = OccupancyGrid()
        msg.header.frame_id = "map"
        msg.info.resolution = 0.05
        msg.info.width = msg.info.height = 200
        msg.info.origin.orientation.w = 1.0
        msg.data = grid.ravel().tolist()
        return msg

    def costmap(self):
        from nav_msgs.msg import OccupancyGrid

        grid = np.full((60, 60), self.costmap_value, dtype=np.int8)
        if self.obstacle_ahead:
            grid[25:35, 33:35] = 100  # 0.3-0.5 m ahead of the robot
        if self.contact:
            grid[29:31, 31] = 100  # 0.1 m ahead: inside the 0.2 m footprint
        msg = OccupancyGrid()
        msg.header.frame_id = self.costmap_frame
        msg.header.stamp = self.now()
        msg.info.resolution = 0.1
        msg.info.width = msg.info.height = 60
        msg.info.origin.position.x = self.pose[0] - 3.0
        msg.info.origin.position.y = self.pose[1] - 3.0
        msg.info.origin.orientation.w = 1.0
        msg.data = grid.ravel().tolist()
        return msg

    def _run(self) -> None:
        import tf2_ros
        from map_msgs.msg import OccupancyGridUpdate
        from nav_msgs.msg import Odometry
        from rosgraph_msgs.msg import Clock

        k = 0
        while not self._stop.is_set():
            now = self.now()
            if self.publish_clock:
                self.clock_pub.publish(Clock(clock=now))
            tf = self._tf_cls()
            tf.header.frame_id, tf.child_frame_id, tf.header.stamp = "odom", "base_link", now
            tf.transform.translation.x, tf.transform.translation.y = self.pose[:2]
            tf.transform.rotation.z = math.sin(self.pose[2] / 2)
            tf.transform.rotation.w = math.cos(self.pose[2] / 2)
            if self.publish_tf:
                self.tf_pub.publish(tf2_ros.TFMessage(transforms=[tf]))
            if self.publish_odom:
                odom = Odometry()
                odom.header.stamp, odom.header.frame_id = now, "odom"
                odom.child_frame_id = "base_link"
                self.odom_pub.publish(odom)
            if self.publish_costmap and k % 4 == 0:
                if self.updates:
                    update = OccupancyGridUpdate()  # nothing changed, the grid is current
                    update.header.stamp, update.header.frame_id = now, "odom"
                    self.update_pub.publish(update)
                else:
                    self.costmap_pub.publish(self.costmap())
            k += 1
            time.sleep(0.05)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        for item in (
            self.tf_pub,
            self.tf_static_pub,
            self.odom_pub,
            self.costmap_pub,
            self.update_pub,
            self.clock_pub,
            self.map_pub,
            self.cmd_sub,
        ):
            item.unregister()


def start_planner(ros_nodes, rospy_client, *params: str, sim_clock=False, **robot_options):
    """A FakeRobot and planner_node on it (extra `_name:=value` params); (robot, client,
    process). With `sim_clock` the node runs on the robot's /clock."""
    from move_base_msgs.msg import MoveBaseAction

    # Other suites leave /use_sim_time set on the shared master: set what this graph runs on.
    rospy_client.set_param("/use_sim_time", bool(sim_clock))
    ns = ros_nodes.namespace
    robot = FakeRobot(rospy_client, ns, sim_clock=sim_clock, **robot_options)
    process = ros_nodes.rosrun(
        "drl_local_planner",
        "planner_node",
        f"/tf:={ns}/tf",
        f"/tf_static:={ns}/tf_static",
        f"/clock:={ns}/clock",
        "_backend:=numpy",
        *params,
    )
    client = QuietClient(f"{ns}/move_base", MoveBaseAction)
    deadline = time.monotonic() + 60
    while not client.wait_for_server(rospy_client.Duration(0.5)):
        if not process.alive() or time.monotonic() > deadline:
            robot.close()
            raise AssertionError(f"planner_node did not come up:\n{process.log()}")
    if sim_clock:
        rospy_client.set_param("/use_sim_time", False)
    return robot, client, process


def QuietClient(*args):
    from drl_local_planner.planner_node import QuietSimpleActionClient

    return QuietSimpleActionClient(*args)


@pytest.fixture
def planner(ros_nodes, rospy_client):
    robot, client, process = start_planner(ros_nodes, rospy_client)
    yield robot, client, process
    robot.close()


def _goal(x, y, frame="map", q=(0.0, 0.0, 0.0, 1.0)):
    from move_base_msgs.msg import MoveBaseGoal

    goal = MoveBaseGoal()
    goal.target_pose.header.frame_id = frame
    goal.target_pose.pose.position.x, goal.target_pose.pose.position.y = x, y
    (
        goal.target_pose.pose.orientation.x,
        goal.target_pose.pose.orientation.y,
        goal.target_pose.pose.orientation.z,
        goal.target_pose.pose.orientation.w,
    ) = q
    return goal


def _send_and_wait(client, goal, timeout=20.0):
    import rospy
    from actionlib_msgs.msg import GoalStatus

    client.send_goal(goal)
    assert client.wait_for_result(rospy.Duration(timeout)), "no result in time"
    return client.get_state(), client.get_goal_status_text(), GoalStatus


@pytest.mark.parametrize(
    ("goal_args", "expected"),
    [
        ((math.nan, 2.0), "NaN"),
        ((2.0, math.inf), "infinite"),
        ((2.0, 2.0, "map", (0.0, 0.0, 0.0, 0.0)), "zero-length quaternion"),
        ((2.0, 2.0, "map", (0.7071, 0.0, 0.0, 0.7071)), "not a rotation about z"),
        ((2.0, 2.0, "no_such_frame"), "unknown"),
        ((3.25, 5.25), "inside an obstacle"),
        ((8.5, 8.5), "no path"),
        ((25.0, 2.0), "outside the map"),
    ],
)
def test_invalid_goals_are_aborted_with_the_reason(planner, goal_args, expected):
    robot, client, process = planner
    state, text, status = _send_and_wait(client, _goal(*goal_args))
    assert state == status.ABORTED
    assert expected in text, text
    assert process.alive()
    if robot.cmds:
        last = robot.cmds[-1]
        assert last.linear.x == 0.0 and last.angular.z == 0.0


def test_goal_within_tolerance_succeeds_with_zero_twist(planner):
    robot, client, _ = planner
    state, text, status = _send_and_wait(client, _goal(1.1, 1.05))
    assert state == status.SUCCEEDED, text
    assert "goal reached" in text
    _wait_for(lambda: robot.cmds, 5.0, "a zero twist")
    assert robot.cmds[-1].linear.x == 0.0 and robot.cmds[-1].angular.z == 0.0


def _drive_goal(planner, goal=(5.0, 1.0)):
    robot, client, process = planner
    client.send_goal(_goal(*goal))
    _wait_for(lambda: len(robot.cmds) >= 5, 20.0, "commands", process)
    return robot, client, process


def test_commands_are_finite_and_within_limits_while_driving(planner):
    robot, client, _ = _drive_goal(planner)
    time.sleep(1.0)
    client.cancel_all_goals()
    for cmd in robot.cmds:
        assert math.isfinite(cmd.linear.x) and math.isfinite(cmd.angular.z)
        assert 0.0 <= cmd.linear.x <= 0.6 + 1e-9 and abs(cmd.angular.z) <= 0.9 + 1e-9


def test_an_unchanged_plan_is_sent_once_and_visualisation_goes_to_subscribers(
    planner, rospy_client
):
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path

    robot, client, process = planner
    plans, local_goals = [], []
    subs = [
        rospy_client.Subscriber(f"{robot.ns}/planner/global_plan", Path, plans.append),
        rospy_client.Subscriber(f"{robot.ns}/planner/local_goal", PoseStamped, local_goals.append),
    ]
    try:
        _wait_for(lambda: all(s.get_num_connections() for s in subs), 10.0, "connections")
        client.send_goal(_goal(5.0, 1.0))
        _wait_for(lambda: local_goals, 20.0, "a local goal", process)
        # Replanning runs every 2 s (~planner_frequency 0.5); the fake robot stands still, so
        # every replan finds the same path, which the latched topic already holds.
        time.sleep(3.0)
        assert len(plans) == 1
        assert [(p.pose.position.x, p.pose.position.y) for p in plans[0].poses][-1] == (
            pytest.approx(5.0, abs=0.05),
            pytest.approx(1.0, abs=0.05),
        )
        assert all(g.header.frame_id == "odom" for g in local_goals)
        client.send_goal(_goal(4.0, 2.0))  # a new goal: its plan goes out
        _wait_for(lambda: len(plans) == 2, 10.0, "the new goal's plan", process)
        client.cancel_all_goals()
    finally:
        for sub in subs:
            sub.unregister()


def test_preemption_and_cancel_publish_zero(planner):
    robot, client, _ = _drive_goal(planner)
    client.cancel_all_goals()
    _wait_for(lambda: client.get_state() in (2, 8), 10.0, "PREEMPTED state")  # PREEMPTED/RECALLED
    time.sleep(0.5)
    last = robot.cmds[-1]
    assert last.linear.x == 0.0 and last.angular.z == 0.0


@pytest.mark.parametrize("stop_input", ["costmap", "odom", "tf"])
def test_stale_input_gives_zero_twist_within_one_period(planner, stop_input):
    robot, client, process = _drive_goal(planner)
    setattr(robot, f"publish_{stop_input}", False)
    stopped_at = time.monotonic()
    time.sleep(2.0)
    # Timeout 0.5 s + one control period 0.2 s (+ scheduling slack): all later commands zero.
    late = [c for c, t in zip(robot.cmds, robot.cmd_times) if t > stopped_at + 0.9]
    assert late, "the planner stopped publishing instead of sending zero twists"
    assert all(c.linear.x == 0.0 and c.angular.z == 0.0 for c in late)
    assert "zero" in process.log() or "stale" in process.log()
    # Fresh data again: commands resume (the untrained policy may still choose zero speed).
    setattr(robot, f"publish_{stop_input}", True)
    count = len(robot.cmds)
    _wait_for(lambda: len(robot.cmds) > count + 3, 10.0, "commands after recovery", process)
    client.cancel_all_goals()


def test_malformed_costmap_is_rejected_and_the_robot_stopped(planner, rospy_client):
    robot, client, process = _drive_goal(planner)
    robot.publish_costmap = False
    time.sleep(0.3)
    bad = robot.costmap()
    bad.data = bad.data[:-5]  # data length != width * height
    sent_at = time.monotonic()
    for _ in range(5):
        robot.costmap_pub.publish(bad)
        time.sleep(0.1)
    time.sleep(0.5)
    after = [c for c, t in zip(robot.cmds, robot.cmd_times) if t > sent_at + 0.4]
    assert after and all(c.linear.x == 0.0 and c.angular.z == 0.0 for c in after)
    _wait_for(lambda: "costmap rejected" in process.log(), 5.0, "rejection log", process)
    assert process.alive()
    client.cancel_all_goals()


def test_obstacle_in_stop_zone_zeroes_the_command(ros_nodes, rospy_client):
    import actionlib
    from move_base_msgs.msg import MoveBaseAction

    rospy_client.set_param("/use_sim_time", False)
    ns = ros_nodes.namespace
    robot = FakeRobot(rospy_client, ns, obstacle_ahead=True)
    try:
        # max_acc high and a 'policy' that can only go fast: the safety layer must stop it.
        process = ros_nodes.rosrun(
            "drl_local_planner",
            "planner_node",
            f"/tf:={ns}/tf",
            f"/tf_static:={ns}/tf_static",
            "_backend:=numpy",
        )
        client = actionlib.SimpleActionClient(f"{ns}/move_base", MoveBaseAction)
        assert client.wait_for_server(rospy_client.Duration(60.0)), process.log()
        client.send_goal(_goal(5.0, 1.0))
        _wait_for(lambda: len(robot.cmds) >= 5, 20.0, "commands", process)
        # 0.6 m/s would sweep the footprint into the wall within one period: never sent.
        assert all(c.linear.x <= 0.4 + 1e-9 for c in robot.cmds)
        client.cancel_all_goals()
    finally:
        robot.close()


def test_shutdown_publishes_zero(planner):
    robot, _client, process = _drive_goal(planner)
    process.stop()
    time.sleep(0.5)
    assert robot.cmds[-1].linear.x == 0.0 and robot.cmds[-1].angular.z == 0.0


@pytest.mark.parametrize("kind", ["dwa", "vfh", "ppo"])
def test_the_node_hosts_every_planner_behind_the_same_action_server(ros_nodes, rospy_client, kind):
    """`_planner:=dwa|vfh|ppo`: the same action server, topics and safety layer; the scan
    planners read `scan` and stop when it goes stale."""
    import actionlib
    from move_base_msgs.msg import MoveBaseAction
    from sensor_msgs.msg import LaserScan

    rospy_client.set_param("/use_sim_time", False)
    ns = ros_nodes.namespace
    robot = FakeRobot(rospy_client, ns)
    scan_pub = rospy_client.Publisher(f"{ns}/scan", LaserScan, queue_size=1)
    stop_scan = threading.Event()

    def publish_scans():
        while not stop_scan.is_set():
            scan = LaserScan()
            scan.header.stamp, scan.header.frame_id = rospy_client.Time.now(), "base_link"
            scan.angle_min, scan.angle_max = -math.pi / 2, math.pi / 2
            scan.angle_increment = math.pi / 359
            scan.range_min, scan.range_max = 0.05, 10.0
            scan.ranges = [math.inf] * 360
            scan_pub.publish(scan)
            time.sleep(0.1)

    scanner = threading.Thread(target=publish_scans, daemon=True)
    scanner.start()
    process = ros_nodes.rosrun(
        "drl_local_planner",
        "planner_node",
        f"/tf:={ns}/tf",
        f"/tf_static:={ns}/tf_static",
        f"_planner:={kind}",
    )
    try:
        client = actionlib.SimpleActionClient(f"{ns}/move_base", MoveBaseAction)
        deadline = time.monotonic() + 60
        while not client.wait_for_server(rospy_client.Duration(0.5)):
            assert process.alive() and time.monotonic() < deadline, process.log()
        client.send_goal(_goal(5.0, 1.0))
        _wait_for(lambda: any(c.linear.x > 0.05 for c in robot.cmds), 20.0, "motion", process)
        if kind in ("vfh", "ppo"):
            stop_scan.set()
            scanner.join(timeout=2.0)
            time.sleep(1.0)  # the 0.5 s scan timeout, then at least one more period
            recent = robot.cmds[-3:]
            assert all(c.linear.x == 0.0 and c.angular.z == 0.0 for c in recent)
            assert "scan" in process.log()
        client.cancel_all_goals()
    finally:
        stop_scan.set()
        robot.close()
        scan_pub.unregister()


# --- issue 12: a planner you can leave running -------------------------------------------


def _zero(cmd) -> bool:
    return cmd.linear.x == 0.0 and cmd.angular.z == 0.0


def _cmds_after(robot, t: float):
    return [c for c, at in zip(list(robot.cmds), list(robot.cmd_times)) if at > t]


class StatsWatcher:
    """planner_node's ~cycle_stats (compute ms, costmap age s), with the wall time of arrival."""

    def __init__(self, rospy, ns: str) -> None:
        from std_msgs.msg import Float64MultiArray

        self.items: List = []
        self.sub = rospy.Subscriber(
            f"{ns}/planner/cycle_stats", Float64MultiArray, self._on, queue_size=50
        )

    def _on(self, msg) -> None:
        self.items.append((time.monotonic(), msg.data[1]))

    def fresh_after(self, t: float, max_age: float = 0.45) -> bool:
        return any(at > t and age < max_age for at, age in list(self.items))

    def close(self) -> None:
        self.sub.unregister()


MISSING = {
    "costmap": {"silent": ("costmap",)},
    "odom": {"silent": ("odom",)},
    "tf": {"costmap_frame": "nowhere"},  # no transform to the grid's frame, ever
}


@pytest.mark.parametrize("missing", sorted(MISSING))
def test_goal_times_out_while_an_input_is_missing(ros_nodes, rospy_client, missing):
    """Finding 1: no costmap, odom or tf must not let a goal hang past ~goal_timeout."""
    robot, client, _process = start_planner(
        ros_nodes, rospy_client, "_goal_timeout:=3.0", **MISSING[missing]
    )
    try:
        time.sleep(1.0)
        state, text, status = _send_and_wait(client, _goal(5.0, 1.0), timeout=12.0)
        assert state == status.ABORTED, text
        assert "not reached within 3" in text, text
        assert _zero(robot.cmds[-1])
    finally:
        robot.close()


def test_patience_runs_out_while_tf_is_missing(ros_nodes, rospy_client):
    robot, client, _process = start_planner(
        ros_nodes, rospy_client, "_controller_patience:=2.0", **MISSING["tf"]
    )
    try:
        time.sleep(1.0)
        state, text, status = _send_and_wait(client, _goal(5.0, 1.0), timeout=12.0)
        assert state == status.ABORTED, text
        assert "no progress" in text and "patience 2" in text, text
    finally:
        robot.close()


def _bad_full_grid(robot):
    bad = robot.costmap()
    bad.data = bad.data[:100]  # 100 values for a 60 x 60 grid
    return bad


def _bad_update(robot):
    from map_msgs.msg import OccupancyGridUpdate

    bad = OccupancyGridUpdate(x=58, y=0, width=5, height=1, data=[100] * 5)  # leaves the grid
    bad.header.stamp, bad.header.frame_id = robot.now(), "odom"
    return bad


@pytest.mark.parametrize("kind", ["full grid", "update"])
def test_one_malformed_costmap_message_is_dropped_and_the_grid_kept(ros_nodes, rospy_client, kind):
    """Finding 2: like costmap_2d for a standing robot, the fake sends one full grid on
    connect and then only updates; one bad message must not blind the planner for ever."""
    robot, client, process = start_planner(ros_nodes, rospy_client, updates=True)
    stats = StatsWatcher(rospy_client, robot.ns)
    try:
        client.send_goal(_goal(5.0, 1.0))
        _wait_for(lambda: stats.fresh_after(0.0), 20.0, "cycles on a fresh costmap", process)
        sent = time.monotonic()
        if kind == "full grid":
            robot.costmap_pub.publish(_bad_full_grid(robot))
        else:
            robot.update_pub.publish(_bad_update(robot))
        _wait_for(lambda: "rejected" in process.log(), 5.0, "the rejection log", process)
        assert "1 dropped" in process.log()
        # Fresh cycles again, on the grid the node kept (and a full grid it asked for).
        _wait_for(lambda: stats.fresh_after(sent + 1.0), 5.0, "fresh cycles", process)
        assert "no valid costmap" not in process.log()
        client.cancel_all_goals()
    finally:
        stats.close()
        robot.close()


def test_stopped_sim_clock_gives_zero_twist_in_wall_time(ros_nodes, rospy_client):
    """Finding 4: the simulator pauses (clock and data stop, links stay): the last command
    must not stand. Zero within clock_timeout (0.5 s) + one period (0.2 s) of wall time."""
    robot, client, process = start_planner(ros_nodes, rospy_client, sim_clock=True)
    try:
        client.send_goal(_goal(5.0, 1.0))
        _wait_for(lambda: any(not _zero(c) for c in robot.cmds), 20.0, "motion", process)
        robot.stop_clock()
        robot.publish_costmap = robot.publish_odom = robot.publish_tf = False
        robot.publish_clock = False
        stopped = time.monotonic()
        time.sleep(2.0)
        late = _cmds_after(robot, stopped + 1.0)  # 0.7 s + scheduling slack
        assert late, "nothing published after the clock stopped"
        assert all(_zero(c) for c in late)
        assert len(late) >= 3  # still one zero per period of wall time
        assert "clock stopped" in process.log()
        client.cancel_all_goals()
        _wait_for(lambda: client.get_state() in (2, 8), 5.0, "the cancel answered", process)
    finally:
        robot.close()


@pytest.mark.parametrize("gone", ["costmap", "odom", "clock"])
def test_a_vanished_publisher_gives_zero_twist_within_one_period(ros_nodes, rospy_client, gone):
    """Finding 5 (and a killed simulator): when the node publishing an input dies, its
    link drops at once; the next cycle sends zero, not one more command on old data."""
    robot, client, process = start_planner(ros_nodes, rospy_client, sim_clock=(gone == "clock"))
    try:
        client.send_goal(_goal(5.0, 1.0))
        _wait_for(lambda: len(robot.cmds) > 3 and not _zero(robot.cmds[-1]), 20.0, "motion")
        setattr(robot, f"publish_{gone}", False)
        getattr(robot, f"{gone}_pub").unregister()
        gone_at = time.monotonic()
        time.sleep(1.0)
        # One period (0.2 s) plus generous scheduling slack, well under the 0.5 s timeout
        # that alone stopped the robot before (measured: the first zero 0.17-0.20 s after).
        late = _cmds_after(robot, gone_at + 0.1)  # a cycle under way at the fault may end
        assert late and all(_zero(c) for c in late)
        first = min(t for t in robot.cmd_times if t > gone_at + 0.1)
        assert first < gone_at + 0.4, first - gone_at
        assert "no publisher connected" in process.log() or "no /clock publisher" in process.log()
        client.cancel_all_goals()
    finally:
        robot.close()


def _raw_goal(ns_client, goal_id: str, stamp, x: float, y: float):
    from move_base_msgs.msg import MoveBaseActionGoal

    msg = MoveBaseActionGoal()
    msg.header.stamp = stamp
    msg.goal_id.id, msg.goal_id.stamp = goal_id, stamp
    msg.goal.target_pose.header.frame_id = "map"
    msg.goal.target_pose.pose.position.x, msg.goal.target_pose.pose.position.y = x, y
    msg.goal.target_pose.pose.orientation.w = 1.0
    return msg


def test_time_jumping_back_keeps_the_action_server_alive(ros_nodes, rospy_client):
    """Finding 3: a simulator restart sends the clock back. The goal goes on (not 'planner
    shutting down'), /move_base/status keeps coming, and a goal stamped in the new time is
    accepted, not RECALLED. Goals are stamped in sim time, as a sim-time client does."""
    from actionlib_msgs.msg import GoalStatus, GoalStatusArray
    from move_base_msgs.msg import MoveBaseActionGoal

    robot, client, process = start_planner(ros_nodes, rospy_client, sim_clock=True)
    ns = robot.ns
    statuses: List = []
    status_sub = rospy_client.Subscriber(
        f"{ns}/move_base/status", GoalStatusArray, lambda m: statuses.append(m), queue_size=50
    )
    goal_pub = rospy_client.Publisher(f"{ns}/move_base/goal", MoveBaseActionGoal, queue_size=10)
    stats = StatsWatcher(rospy_client, ns)

    def state_of(goal_id):
        for msg in reversed(list(statuses)):
            for st in msg.status_list:
                if st.goal_id.id == goal_id:
                    return st.status, st.text
        return None, ""

    try:
        _wait_for(lambda: goal_pub.get_num_connections() > 0, 10.0, "goal link", process)
        goal_pub.publish(_raw_goal(ns, "before", robot.now(), 5.0, 1.0))
        _wait_for(lambda: state_of("before")[0] == GoalStatus.ACTIVE, 10.0, "goal active", process)
        robot.jump_back(100.0)
        jumped = time.monotonic()
        time.sleep(1.5)
        assert state_of("before")[0] == GoalStatus.ACTIVE, state_of("before")
        assert "planner shutting down" not in process.log()
        count = len(statuses)
        time.sleep(1.0)
        assert len(statuses) >= count + 3, "move_base/status went silent after the jump"
        goal_pub.publish(_raw_goal(ns, "after", robot.now(), 4.0, 2.0))
        _wait_for(lambda: state_of("after")[0] is not None, 5.0, "the new goal's status", process)
        time.sleep(1.0)
        assert state_of("after")[0] == GoalStatus.ACTIVE, state_of("after")
        _wait_for(lambda: stats.fresh_after(jumped + 1.0), 5.0, "cycles in the new time", process)
        assert "time jumped back" in process.log()
        client.cancel_all_goals()
    finally:
        stats.close()
        status_sub.unregister()
        goal_pub.unregister()
        robot.close()


def test_feedback_carries_the_robot_orientation(ros_nodes, rospy_client):
    robot, client, process = start_planner(ros_nodes, rospy_client)
    try:
        robot.pose[2] = 0.5
        feedback = []
        client.send_goal(_goal(5.0, 1.0), feedback_cb=feedback.append)
        _wait_for(lambda: len(feedback) > 2, 20.0, "feedback", process)
        q = feedback[-1].base_position.pose.orientation
        assert (q.z, q.w) == (
            pytest.approx(math.sin(0.25), abs=1e-6),
            pytest.approx(math.cos(0.25), abs=1e-6),
        )
        client.cancel_all_goals()
    finally:
        robot.close()


class PlanSender:
    def __init__(self, rospy, ns: str) -> None:
        from nav_msgs.msg import Path

        self.rospy = rospy
        self.pub = rospy.Publisher(f"{ns}/plan", Path, queue_size=10)
        self.plans: List = []
        self.sub = rospy.Subscriber(f"{ns}/planner/global_plan", Path, self.plans.append)

    def send(self, points, stamp):
        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import Path

        msg = Path()
        msg.header.frame_id, msg.header.stamp = "map", stamp
        for x, y in points:
            pose = PoseStamped()
            pose.header = msg.header
            pose.pose.position.x, pose.pose.position.y = x, y
            pose.pose.orientation.w = 1.0
            msg.poses.append(pose)
        self.pub.publish(msg)

    def close(self) -> None:
        self.pub.unregister()
        self.sub.unregister()


def _external(ros_nodes, rospy_client, *params):
    robot, client, process = start_planner(
        ros_nodes, rospy_client, "_use_external_plan:=true", *params
    )
    sender = PlanSender(rospy_client, robot.ns)
    _wait_for(lambda: sender.pub.get_num_connections() > 0, 10.0, "plan link", process)
    return robot, client, process, sender


def test_external_plan_goal_inside_an_obstacle_is_rejected(ros_nodes, rospy_client):
    robot, client, _process, sender = _external(ros_nodes, rospy_client)
    try:
        sender.send([(1.0, 1.0), (3.25, 5.25)], rospy_client.Time.now())
        time.sleep(0.5)
        state, text, status = _send_and_wait(client, _goal(3.25, 5.25), timeout=10.0)
        assert state == status.ABORTED, text
        assert "inside an obstacle" in text
    finally:
        sender.close()
        robot.close()


def test_external_plan_empty_aborts_and_old_stamps_are_dropped(ros_nodes, rospy_client):
    robot, client, process, sender = _external(ros_nodes, rospy_client, "_planner_frequency:=4")
    try:
        first = [(1.0, 1.0), (3.0, 1.0), (5.0, 1.0)]
        stamp = rospy_client.Time.now()
        sender.send(first, stamp)
        time.sleep(0.5)
        client.send_goal(_goal(5.0, 1.0))
        _wait_for(lambda: sender.plans, 10.0, "the plan followed", process)
        # An older plan (out of order) must not replace the newer one.
        sender.send([(1.0, 1.0), (2.0, 3.0), (5.0, 1.0)], stamp - rospy_client.Duration(1.0))
        time.sleep(1.0)
        assert [(p.pose.position.x, p.pose.position.y) for p in sender.plans[-1].poses] == first
        assert "out of order" in process.log()
        # An empty plan: the global planner has no path; the goal ends with that reason.
        sender.send([], rospy_client.Time.now())
        assert client.wait_for_result(rospy_client.Duration(10.0))
        assert client.get_state() == 4, client.get_goal_status_text()  # ABORTED
        assert "empty plan" in client.get_goal_status_text()
        assert _zero(robot.cmds[-1])
    finally:
        sender.close()
        robot.close()


def test_quiet_client_ignores_late_status_of_an_old_goal(rospy_client, monkeypatch):
    """Finding 7: 'Got a transition callback on a goal handle that we're not tracking' is
    the stock client's complaint about a goal it replaced; bringup and the simple-goal
    relay use a client that ignores those."""
    import actionlib
    import rospy
    from move_base_msgs.msg import MoveBaseAction

    from drl_local_planner.planner_node import QuietSimpleActionClient

    errors = []
    monkeypatch.setattr(rospy, "logerr", lambda *a, **k: errors.append(a))
    stock = actionlib.SimpleActionClient("/quiet_probe", MoveBaseAction)
    quiet = QuietSimpleActionClient("/quiet_probe", MoveBaseAction)
    old_handle = object()
    stock.gh = quiet.gh = object()
    stock._handle_transition(old_handle)
    assert errors, "the stock client no longer complains: drop QuietSimpleActionClient"
    errors.clear()
    quiet._handle_transition(old_handle)
    quiet._handle_feedback(old_handle, None)
    assert errors == []


def test_start_touching_an_obstacle_plans_from_the_nearest_free_cell(ros_nodes, rospy_client):
    """Finding 6: touching an obstacle, every goal was refused ('start is inside an
    obstacle'); now the plan starts at the nearest free cell."""
    robot, client, process = start_planner(ros_nodes, rospy_client)
    plans: List = []
    from nav_msgs.msg import Path

    sub = rospy_client.Subscriber(f"{robot.ns}/planner/global_plan", Path, plans.append)
    try:
        robot.pose[:] = [2.88, 5.25, 0.0]  # 0.12 m from the block at x = 3.0: in contact
        time.sleep(0.5)
        client.send_goal(_goal(1.0, 1.0))
        _wait_for(lambda: plans, 10.0, "a plan", process)
        first = plans[-1].poses[0].pose.position
        assert (first.x, first.y) == (pytest.approx(2.88), pytest.approx(5.25))
        assert client.get_state() == 1, client.get_goal_status_text()  # ACTIVE
        assert "in contact: planning from" in process.log()
        client.cancel_all_goals()
    finally:
        sub.unregister()
        robot.close()


def test_recovery_backs_off_then_aborts_naming_what_was_tried(ros_nodes, rospy_client):
    """Finding 6: in contact with an obstacle ahead, patience runs out; the back-off drives
    along the reverse of the motion (the stop zone lets it move away), then the goal ends."""
    robot, client, process = start_planner(
        ros_nodes,
        rospy_client,
        "_controller_patience:=1.0",
        "_recovery_behaviors:=[clear_costmap, back_off]",
        contact=True,
    )
    try:
        state, text, status = _send_and_wait(client, _goal(5.0, 1.0), timeout=20.0)
        assert state == status.ABORTED, text
        assert "recovery behaviours tried: clear_costmap, back_off" in text, text
        backs = [c for c in robot.cmds if c.linear.x < 0.0]
        assert backs and all(c.linear.x == pytest.approx(-0.1) for c in backs)
        assert "recovery: back_off" in process.log()
        # The fake robot stands still: the node says the base did not follow (it claimed
        # "backed off 0.26 m" from its commands alone).
        assert "the base does not drive backwards" in process.log(), process.log_tail()
        assert _zero(robot.cmds[-1])
    finally:
        robot.close()


def test_move_base_services_make_plan_clear_costmaps_and_current_goal(ros_nodes, rospy_client):
    """move_base parity: make_plan (nav_msgs/GetPlan), clear_costmaps (forwarded to the
    costmap's own service) and the latched current_goal."""
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.srv import GetPlan
    from std_srvs.srv import Empty, EmptyResponse

    robot, client, process = start_planner(ros_nodes, rospy_client)
    ns = robot.ns
    cleared = []
    costmap_clear = rospy_client.Service(
        f"{ns}/costmap/clear_costmaps", Empty, lambda req: cleared.append(1) or EmptyResponse()
    )
    goals: List = []
    sub = rospy_client.Subscriber(f"{ns}/move_base/current_goal", PoseStamped, goals.append)
    try:
        rospy_client.wait_for_service(f"{ns}/move_base/make_plan", timeout=10.0)
        make_plan = rospy_client.ServiceProxy(f"{ns}/move_base/make_plan", GetPlan)
        start, goal = PoseStamped(), PoseStamped()
        start.header.frame_id = goal.header.frame_id = "map"
        start.pose.position.x, start.pose.position.y = 1.0, 1.0
        goal.pose.position.x, goal.pose.position.y = 5.0, 6.0
        start.pose.orientation.w = goal.pose.orientation.w = 1.0
        plan = make_plan(start=start, goal=goal, tolerance=0.0).plan
        xy = [(p.pose.position.x, p.pose.position.y) for p in plan.poses]
        assert plan.header.frame_id == "map" and len(xy) > 10
        assert xy[0] == (1.0, 1.0) and xy[-1] == (5.0, 6.0)
        goal.pose.position.x, goal.pose.position.y = 3.25, 5.25  # inside the block
        assert make_plan(start=start, goal=goal, tolerance=0.0).plan.poses == []
        rospy_client.ServiceProxy(f"{ns}/move_base/clear_costmaps", Empty)()
        assert cleared == [1]
        client.send_goal(_goal(4.0, 2.0, q=(0.0, 0.0, math.sin(0.3), math.cos(0.3))))
        _wait_for(lambda: goals, 10.0, "current_goal", process)
        q = goals[-1].pose.orientation
        assert goals[-1].header.frame_id == "map"
        assert (goals[-1].pose.position.x, goals[-1].pose.position.y) == (4.0, 2.0)
        assert (q.z, q.w) == (pytest.approx(math.sin(0.3)), pytest.approx(math.cos(0.3)))
        client.cancel_all_goals()
    finally:
        sub.unregister()
        costmap_clear.shutdown()
        robot.close()


def test_yaw_goal_tolerance_turns_in_place_before_success(ros_nodes, rospy_client):
    """move_base parity: ~yaw_goal_tolerance; within the xy tolerance the node turns to the
    goal's heading (v = 0) and succeeds once it is within the yaw tolerance."""
    robot, client, process = start_planner(ros_nodes, rospy_client, "_yaw_goal_tolerance:=0.1")
    try:
        q = (0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4))  # facing +y
        client.send_goal(_goal(1.05, 1.0, q=q))
        _wait_for(lambda: any(c.angular.z > 0.1 for c in robot.cmds), 20.0, "a turn", process)
        assert client.get_state() == 1  # still ACTIVE: the heading is 90 degrees off
        turning = [c for c in robot.cmds if c.angular.z > 0.1]
        assert all(c.linear.x == 0.0 for c in turning)
        robot.pose[2] = math.pi / 2 - 0.05
        assert client.wait_for_result(rospy_client.Duration(10.0))
        assert client.get_state() == 3, client.get_goal_status_text()  # SUCCEEDED
        assert "heading" in client.get_goal_status_text()
    finally:
        robot.close()


def test_quiet_client_keeps_a_transition_that_comes_before_send_goal_returns(rospy_client):
    """A goal the server aborts at once: its DONE can arrive from the status thread before
    send_goal stored the handle. The stock client dropped it (with the 'not tracking' error)
    and bringup waited for a result that never came (a TIMEOUT instead of ABORTED)."""
    from actionlib import CommState, SimpleGoalState
    from actionlib_msgs.msg import GoalStatus
    from move_base_msgs.msg import MoveBaseAction, MoveBaseGoal

    from drl_local_planner.planner_node import QuietSimpleActionClient

    class Handle:
        def __init__(self, machine):
            self.comm_state_machine = machine

        def __eq__(self, other):
            return other is not None and self.comm_state_machine is other.comm_state_machine

        def get_comm_state(self):
            return CommState.DONE

        def get_goal_status(self):
            return GoalStatus.ABORTED

        def get_result(self):
            return None

        def get_goal_status_text(self):
            return "aborted at once"

    client = QuietSimpleActionClient("/early_probe", MoveBaseAction)
    machine = object()

    def send_goal(goal, transition_cb, feedback_cb):
        transition_cb(Handle(machine))  # the server's answer, before the handle is returned
        return Handle(machine)

    client.action_client.send_goal = send_goal
    done = []
    client.send_goal(MoveBaseGoal(), done_cb=lambda status, result: done.append(status))
    assert client.simple_state == SimpleGoalState.DONE
    assert done == [GoalStatus.ABORTED]


def test_goals_and_cancels_stamped_in_the_future_do_not_lock_the_action_server(
    ros_nodes, rospy_client
):
    """Found by tests/test_fuzz.py: actionlib orders goals by stamp, so one goal stamped in
    the future made every later goal 'older than the current one' (cancelled at once), and
    one cancel stamped in the future cancelled every goal until then. Such stamps are now
    taken as 'now' when they arrive."""
    from actionlib_msgs.msg import GoalID
    from move_base_msgs.msg import MoveBaseActionGoal

    robot, client, process = start_planner(ros_nodes, rospy_client)
    ns = robot.ns
    goal_pub = rospy_client.Publisher(f"{ns}/move_base/goal", MoveBaseActionGoal, queue_size=1)
    cancel_pub = rospy_client.Publisher(f"{ns}/move_base/cancel", GoalID, queue_size=1)
    future = rospy_client.Time.now() + rospy_client.Duration(1000.0)
    try:
        _wait_for(lambda: goal_pub.get_num_connections() > 0, 10.0, "goal link", process)
        _wait_for(lambda: cancel_pub.get_num_connections() > 0, 10.0, "cancel link", process)
        goal_pub.publish(_raw_goal(ns, "from-the-future", future, 5.0, 1.0))
        time.sleep(0.5)
        client.send_goal(_goal(4.0, 2.0))
        _wait_for(lambda: client.get_state() == 1, 10.0, "the later goal ACTIVE", process)
        cancel_pub.publish(GoalID(stamp=future, id=""))
        _wait_for(lambda: client.get_state() in (2, 8), 10.0, "the goal cancelled", process)
        client.send_goal(_goal(4.0, 2.0))
        _wait_for(lambda: client.get_state() == 1, 10.0, "a goal after the cancel", process)
        _wait_for(lambda: not _zero(robot.cmds[-1]), 10.0, "driving", process)
        client.cancel_all_goals()
    finally:
        goal_pub.unregister()
        cancel_pub.unregister()
        robot.close()


def test_a_frame_name_tf2_cannot_take_is_an_unknown_frame(ros_nodes, rospy_client):
    """Found by tests/test_fuzz.py: a frame id with a NUL character made tf2 raise
    ValueError, which escaped make_plan's handler (a traceback, no answer)."""
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.srv import GetPlan

    robot, client, process = start_planner(ros_nodes, rospy_client)
    try:
        rospy_client.wait_for_service(f"{robot.ns}/move_base/make_plan", timeout=10.0)
        make_plan = rospy_client.ServiceProxy(f"{robot.ns}/move_base/make_plan", GetPlan)
        goal = PoseStamped()
        goal.header.frame_id = "od\x00om"
        goal.pose.position.x, goal.pose.orientation.w = 2.0, 1.0
        assert make_plan(start=PoseStamped(), goal=goal, tolerance=0.0).plan.poses == []
        assert "is unknown" in process.log() and "Traceback" not in process.log()
        state, text, status = _send_and_wait(client, _goal(2.0, 1.0, frame="od\x00om"))
        assert state == status.ABORTED and "is unknown" in text, text
    finally:
        robot.close()


def test_the_status_timer_is_quiet_when_topics_close_at_shutdown(monkeypatch):
    """Found in a soak: at node exit actionlib's status timer published to a closed topic
    and its thread printed a traceback. At shutdown that error is dropped; before, it is not."""
    import rospy

    from drl_local_planner import ros_time

    class ClosingServer:
        calls = 0

        def publish_status_async(self, event):
            ClosingServer.calls += 1
            raise rospy.ROSException("publish() to a closed topic")

    publish = ros_time.status_publisher(ClosingServer())
    monkeypatch.setattr(rospy.core, "is_shutdown_requested", lambda: False)
    with pytest.raises(rospy.ROSException):
        publish(None)
    # Shutdown requested between the check and the publish: the closed topic is expected.
    requested = iter([False, True])
    monkeypatch.setattr(rospy.core, "is_shutdown_requested", lambda: next(requested))
    publish(None)
    # Shutdown requested before the timer fires: nothing is published.
    monkeypatch.setattr(rospy.core, "is_shutdown_requested", lambda: True)
    publish(None)
    assert ClosingServer.calls == 2


class _SlowTransport:
    """A TCPROS transport as rospy's QueuedConnection sees it, whose socket write takes
    `delay` seconds (a writer thread the scheduler runs late)."""

    def __init__(self, delay: float) -> None:
        self.delay, self.done, self.stat_num_msg, self.written = delay, False, 0, []
        self.endpoint_id = "slow"

    def set_cleanup_callback(self, callback) -> None:
        self.cleanup = callback

    def write_data(self, data) -> bool:
        time.sleep(self.delay)
        self.written.append(data)
        self.stat_num_msg += 1
        return True

    def close(self) -> None:
        self.done = True
        self.cleanup(self)


class _QueuedPublisher:
    """rospy.Publisher's shape: `impl.connections`, and a publish that only queues."""

    def __init__(self, connection) -> None:
        self.impl = types.SimpleNamespace(connections=[connection])

    def publish(self, message) -> None:
        buffer = io.BytesIO()
        message.serialize(buffer)
        for connection in self.impl.connections:
            connection.write_data(buffer.getvalue())


def test_the_shutdown_zero_twist_is_written_before_the_hook_returns():
    """A cmd_vel publisher with a queue_size only queues: rospy closes the connections right
    after the shutdown hooks, and a late writer thread then drops the zero twist (the flaky
    `test_shutdown_publishes_zero`). The hook now waits until it is written; before, it
    returned with the zero still queued."""
    from geometry_msgs.msg import Twist
    from rospy.impl.tcpros_pubsub import QueuedConnection

    from drl_local_planner.planner_node import PlannerNode

    transport = _SlowTransport(delay=0.2)
    node = types.SimpleNamespace(
        _cmd_lock=threading.Lock(), cmd_pub=_QueuedPublisher(QueuedConnection(transport, 1))
    )
    try:
        PlannerNode._publish_shutdown_zero(node)
        assert len(transport.written) == 1
        zero = Twist().deserialize(transport.written[0])
        assert zero.linear.x == 0.0 and zero.angular.z == 0.0
    finally:
        transport.close()


def test_publish_and_flush_gives_up_after_its_timeout_and_on_a_closed_connection():
    from geometry_msgs.msg import Twist
    from rospy.impl.tcpros_pubsub import QueuedConnection

    from drl_local_planner.ros_time import publish_and_flush

    slow = _SlowTransport(delay=1.0)
    try:
        started = time.monotonic()
        assert not publish_and_flush(_QueuedPublisher(QueuedConnection(slow, 1)), Twist(), 0.1)
        assert time.monotonic() - started < 0.5
    finally:
        slow.close()
    closed = _SlowTransport(delay=0.0)
    connection = QueuedConnection(closed, 1)
    closed.close()
    assert publish_and_flush(_QueuedPublisher(connection), Twist(), 1.0)
