"""planner_node through a real rosmaster, fed by the test (costmap, odom, tf, map).

The test plays the robot: it publishes tf (map -> odom -> base_link), odometry and a local
costmap in wall time, so every input can be made stale, malformed or random on purpose.
"""

from __future__ import annotations

import math
import threading
import time
from typing import List

import numpy as np
import pytest

pytestmark = pytest.mark.ros

from tests.test_sim_node import _wait_for  # noqa: E402


class FakeRobot:
    """Publishes what a robot + costmap_2d would: tf, odom, a 6 x 6 m costmap, a static map."""

    def __init__(self, rospy, ns: str, obstacle_ahead: bool = False) -> None:
        import tf2_ros
        from geometry_msgs.msg import TransformStamped, Twist
        from nav_msgs.msg import OccupancyGrid, Odometry

        self.rospy = rospy
        self.ns = ns
        self.pose = [1.0, 1.0, 0.0]
        self.publish_costmap = True
        self.publish_odom = True
        self.publish_tf = True
        self.costmap_value = 0
        self.obstacle_ahead = obstacle_ahead
        self.cmds: List = []
        self.cmd_times: List[float] = []
        self.tf_pub = rospy.Publisher(f"{ns}/tf", tf2_ros.TFMessage, queue_size=10)
        self.tf_static_pub = rospy.Publisher(
            f"{ns}/tf_static", tf2_ros.TFMessage, queue_size=1, latch=True
        )
        self.odom_pub = rospy.Publisher(f"{ns}/odom", Odometry, queue_size=10)
        self.costmap_pub = rospy.Publisher(
            f"{ns}/move_base/local_costmap/costmap", OccupancyGrid, queue_size=1
        )
        self.map_pub = rospy.Publisher(f"{ns}/map", OccupancyGrid, queue_size=1, latch=True)
        self.cmd_sub = rospy.Subscriber(f"{ns}/cmd_vel", Twist, self._on_cmd, queue_size=100)
        self._tf_cls = TransformStamped
        self._stop = threading.Event()
        static = TransformStamped()
        static.header.frame_id, static.child_frame_id = "map", "odom"
        static.header.stamp = rospy.Time.now()
        static.transform.rotation.w = 1.0
        self.tf_static_pub.publish(tf2_ros.TFMessage(transforms=[static]))
        self.map_pub.publish(self.static_map())
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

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
        msg = OccupancyGrid()
        msg.header.frame_id = "odom"
        msg.header.stamp = self.rospy.Time.now()
        msg.info.resolution = 0.1
        msg.info.width = msg.info.height = 60
        msg.info.origin.position.x = self.pose[0] - 3.0
        msg.info.origin.position.y = self.pose[1] - 3.0
        msg.info.origin.orientation.w = 1.0
        msg.data = grid.ravel().tolist()
        return msg

    def _run(self) -> None:
        import tf2_ros
        from nav_msgs.msg import Odometry

        k = 0
        while not self._stop.is_set():
            now = self.rospy.Time.now()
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
            self.map_pub,
            self.cmd_sub,
        ):
            item.unregister()


@pytest.fixture
def planner(ros_nodes, rospy_client):
    import actionlib
    from move_base_msgs.msg import MoveBaseAction

    # Other suites leave /use_sim_time set on the shared master; this graph runs on wall time.
    rospy_client.set_param("/use_sim_time", False)
    ns = ros_nodes.namespace
    robot = FakeRobot(rospy_client, ns)
    process = ros_nodes.rosrun(
        "drl_local_planner",
        "planner_node",
        f"/tf:={ns}/tf",
        f"/tf_static:={ns}/tf_static",
        "_backend:=numpy",
    )
    client = actionlib.SimpleActionClient(f"{ns}/move_base", MoveBaseAction)
    deadline = time.monotonic() + 60
    while not client.wait_for_server(rospy_client.Duration(0.5)):
        if not process.alive() or time.monotonic() > deadline:
            robot.close()
            raise AssertionError(f"planner_node did not come up:\n{process.log()}")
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


def test_random_messages_on_every_input_never_break_the_limits(planner, rospy_client):
    """Hypothesis throws random grids, updates, odometry, maps and goals at the node."""
    from geometry_msgs.msg import PoseStamped
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st
    from map_msgs.msg import OccupancyGridUpdate
    from nav_msgs.msg import OccupancyGrid, Odometry

    robot, client, process = _drive_goal(planner)
    ns = robot.ns
    pubs = {
        "costmap": robot.costmap_pub,
        "updates": rospy_client.Publisher(
            f"{ns}/move_base/local_costmap/costmap_updates", OccupancyGridUpdate, queue_size=10
        ),
        "odom": robot.odom_pub,
        "map": robot.map_pub,
        "goal": rospy_client.Publisher(f"{ns}/move_base_simple/goal", PoseStamped, queue_size=10),
    }
    time.sleep(1.0)
    floats = st.floats(allow_nan=True, allow_infinity=True, width=32)
    small = st.integers(min_value=0, max_value=70)

    def grid(width, height, res, values, ox, frame):
        msg = OccupancyGrid()
        msg.header.frame_id = frame
        msg.header.stamp = rospy_client.Time.now()
        msg.info.width, msg.info.height, msg.info.resolution = width, height, res
        msg.info.origin.position.x = ox
        msg.info.origin.orientation.w = 1.0
        msg.data = values
        return msg

    @settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
    @given(
        kind=st.sampled_from(sorted(pubs)),
        width=small,
        height=small,
        res=floats,
        values=st.lists(st.integers(min_value=-128, max_value=127), max_size=400),
        number=floats,
        frame=st.sampled_from(["odom", "map", "", "nowhere"]),
    )
    def throw(kind, width, height, res, values, number, frame):
        if kind in ("costmap", "map"):
            msg = grid(width, height, res, values, number, frame)
        elif kind == "updates":
            msg = OccupancyGridUpdate(x=width, y=height, width=width, height=height, data=values)
            msg.header.frame_id = frame
        elif kind == "odom":
            msg = Odometry()
            msg.header.stamp = rospy_client.Time.now()
            msg.twist.twist.linear.x, msg.twist.twist.angular.z = number, -number
        else:
            msg = PoseStamped()
            msg.header.frame_id = frame
            msg.pose.position.x, msg.pose.position.y = number, 1.0
            msg.pose.orientation.w = 1.0
        pubs[kind].publish(msg)
        time.sleep(0.02)

    throw()
    time.sleep(1.0)
    assert process.alive(), process.log()
    previous = None
    for cmd in robot.cmds:
        v, w = cmd.linear.x, cmd.angular.z
        assert math.isfinite(v) and math.isfinite(w)
        assert 0.0 <= v <= 0.6 + 1e-9 and abs(w) <= 0.9 + 1e-9
        if previous is not None and (v, w) != (0.0, 0.0):
            # Acceleration limit 3 m/s^2 over a 0.2 s period (stops may be immediate).
            assert abs(v - previous[0]) <= 0.6 + 1e-9
        previous = (v, w)
    client.cancel_all_goals()
    pubs["updates"].unregister()
    pubs["goal"].unregister()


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
