"""sim_node through a real rosmaster: the ~reset/~step contract, topics, bad input, faults."""

from __future__ import annotations

import math
import threading
import time
from typing import List

import pytest

pytestmark = pytest.mark.ros


def _wait_for(predicate, timeout: float, what: str, process=None) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if process is not None and not process.alive():
            raise AssertionError(f"node died while waiting for {what}:\n{process.log()}")
        if time.monotonic() > deadline:
            log = process.log() if process is not None else ""
            raise AssertionError(f"timed out waiting for {what}\n{log}")
        time.sleep(0.02)


class SimClient:
    """A test-side client of one sim_node: persistent service proxies and topic buffers."""

    def __init__(self, rospy, namespace: str, process) -> None:
        from geometry_msgs.msg import Twist
        from nav_msgs.msg import Odometry
        from sensor_msgs.msg import LaserScan

        from box2d_sim.msg import Collision
        from box2d_sim.srv import Reset, Step

        self.rospy = rospy
        self.ns = namespace
        self.process = process
        for service in ("reset", "step"):
            name = f"{namespace}/sim/{service}"
            _wait_for(lambda n=name: self._service_up(n), 30.0, name, process)
        self.reset_srv = rospy.ServiceProxy(f"{namespace}/sim/reset", Reset, persistent=True)
        self.step_srv = rospy.ServiceProxy(f"{namespace}/sim/step", Step, persistent=True)
        self.cmd_pub = rospy.Publisher(f"{namespace}/cmd_vel", Twist, queue_size=10)
        self.scans: List = []
        self.odoms: List = []
        self.collisions: List = []
        self._lock = threading.Lock()
        self._subs = [
            rospy.Subscriber(f"{namespace}/scan", LaserScan, self._keep(self.scans), queue_size=50),
            rospy.Subscriber(f"{namespace}/odom", Odometry, self._keep(self.odoms), queue_size=50),
            rospy.Subscriber(
                f"{namespace}/sim/collision", Collision, self._keep(self.collisions), queue_size=50
            ),
        ]
        _wait_for(
            lambda: all(s.get_num_connections() > 0 for s in self._subs), 10.0, "topics", process
        )

    def _service_up(self, name: str) -> bool:
        import rosservice

        try:
            return rosservice.get_service_uri(name) is not None
        except Exception:
            return False

    def _keep(self, store: List):
        def callback(msg):
            with self._lock:
                store.append(msg)

        return callback

    def twist(self, v: float, w: float):
        from geometry_msgs.msg import Twist

        msg = Twist()
        msg.linear.x, msg.angular.z = v, w
        return msg

    def step(self, v: float = 0.0, w: float = 0.0, use_command: bool = True):
        return self.step_srv(use_command=use_command, command=self.twist(v, w))

    def wait_scan_with_stamp(self, stamp, timeout: float = 5.0):
        def found():
            with self._lock:
                return any(s.header.stamp == stamp for s in self.scans)

        _wait_for(found, timeout, f"scan stamped {stamp.to_sec()}", self.process)

    def close(self) -> None:
        for sub in self._subs:
            sub.unregister()
        self.cmd_pub.unregister()
        self.reset_srv.close()
        self.step_srv.close()


def _start(ros_nodes, rospy_client, *params: str):
    process = ros_nodes.rosrun("box2d_sim", "sim_node", "_mode:=lockstep", *params)
    return SimClient(rospy_client, ros_nodes.namespace, process)


def _reset(client, seed: int = 3, **kwargs):
    fields = dict(
        seed=seed,
        num_static_obstacles=-1,
        num_moving_obstacles=-1,
        min_goal_distance=0.0,
        max_goal_distance=0.0,
        arena_size=0.0,
    )
    fields.update(kwargs)
    return client.reset_srv(**fields)


GENERATED = ("_generate:=true", "_num_static_obstacles:=8", "_num_moving_obstacles:=2")


def test_reset_and_step_contract(ros_nodes, rospy_client):
    client = _start(ros_nodes, rospy_client, *GENERATED)
    try:
        reset = _reset(client, seed=5)
        assert reset.success, reset.message
        assert reset.world_id
        distance = math.hypot(reset.goal.x - reset.start.x, reset.goal.y - reset.start.y)
        assert distance > 0.5

        stamps = []
        for _ in range(5):
            answer = client.step(0.3, 0.2)
            assert answer.success, answer.message
            stamps.append(answer.stamp)
            # Every sensor message of the step was sent before the reply: it must arrive.
            client.wait_scan_with_stamp(answer.stamp)
        periods = [(b - a).to_sec() for a, b in zip(stamps, stamps[1:])]
        assert all(abs(p - 0.2) < 1e-9 for p in periods), periods
        assert answer.step_count == 5
        scan = client.scans[-1]
        assert scan.header.frame_id == "laser"
        assert abs((scan.angle_max - scan.angle_min) - math.pi) < 1e-6
        assert len(scan.ranges) == 360
        assert all(r > 0 for r in scan.ranges)
        odom = client.odoms[-1]
        assert odom.header.frame_id == "odom" and odom.child_frame_id == "base_link"
        assert odom.twist.twist.linear.x > 0.0  # it moved forward under the command
    finally:
        client.close()


def test_same_seed_same_rollout_through_ros(ros_nodes, rospy_client):
    client = _start(ros_nodes, rospy_client, *GENERATED)
    try:
        rollouts = []
        for _ in range(2):
            reset = _reset(client, seed=11)
            assert reset.success, reset.message
            poses = []
            for k in range(10):
                answer = client.step(0.4, 0.3 * math.sin(k))
                poses.append((answer.pose.x, answer.pose.y, answer.pose.theta))
            rollouts.append((reset.world_id, (reset.start.x, reset.start.y), poses))
        assert rollouts[0] == rollouts[1]
        other = _reset(client, seed=12)
        assert (other.start.x, other.start.y) != rollouts[0][1]
    finally:
        client.close()


def test_bad_commands_stop_or_clamp_and_node_survives(ros_nodes, rospy_client):
    client = _start(ros_nodes, rospy_client, *GENERATED, "_max_goal_distance:=3.0")
    try:
        assert _reset(client, seed=2).success
        start = client.step(0.0, 0.0)
        answer = client.step(float("nan"), 0.0)
        assert answer.success
        moved = math.hypot(answer.pose.x - start.pose.x, answer.pose.y - start.pose.y)
        assert moved == 0.0  # NaN command: the robot stays put

        answer = client.step(1e9, -1e9)
        assert answer.success  # absurd command clamped, node alive
        odom_speed = None

        def got_odom():
            nonlocal odom_speed
            matching = [o for o in client.odoms if o.header.stamp == answer.stamp]
            if matching:
                odom_speed = matching[-1].twist.twist
            return odom_speed is not None

        _wait_for(got_odom, 5.0, "odom of the clamped step", client.process)
        assert 0.0 < odom_speed.linear.x <= 1.0 + 1e-9
        assert abs(odom_speed.angular.z) <= 3.0
        assert "clamped" in client.process.log() or "limit" in client.process.log()
        assert client.process.alive()
    finally:
        client.close()


def test_impossible_reset_is_refused_with_reason(ros_nodes, rospy_client):
    client = _start(ros_nodes, rospy_client, *GENERATED)
    try:
        answer = _reset(client, seed=1, num_static_obstacles=5000, arena_size=2.0)
        assert not answer.success
        assert answer.message  # names what is impossible
        assert client.process.alive()
        assert _reset(client, seed=1).success  # and it still serves normal resets
    finally:
        client.close()


def test_step_refused_in_free_run(ros_nodes, rospy_client):
    from box2d_sim.srv import Step

    process = ros_nodes.rosrun("box2d_sim", "sim_node", "_real_time_factor:=1.0")
    name = f"{ros_nodes.namespace}/sim/step"
    rospy_client.wait_for_service(name, timeout=30.0)
    answer = rospy_client.ServiceProxy(name, Step)(use_command=False)
    assert not answer.success and "lockstep" in answer.message
    assert process.alive()


def test_free_run_publishes_scans_at_sim_rate(ros_nodes, rospy_client):
    from sensor_msgs.msg import LaserScan

    process = ros_nodes.rosrun("box2d_sim", "sim_node", "_real_time_factor:=1.0")
    stamps = []
    sub = rospy_client.Subscriber(
        f"{ros_nodes.namespace}/scan", LaserScan, lambda m: stamps.append(m.header.stamp)
    )
    try:
        _wait_for(lambda: len(stamps) >= 2, 30.0, "first scans", process)
        first_wall, first_count = time.monotonic(), len(stamps)
        time.sleep(2.0)
        rate = (len(stamps) - first_count) / (time.monotonic() - first_wall)
        assert 3.0 < rate < 7.0, rate  # 5 Hz lidar at real time (generous bounds)
        sim_span = (stamps[-1] - stamps[first_count - 1]).to_sec()
        assert sim_span > 1.0
        assert rospy_client.get_param("/use_sim_time") is True
    finally:
        sub.unregister()


def test_command_timeout_stops_the_base(ros_nodes, rospy_client):
    """Planner killed while driving: the base stops within cmd_timeout by itself."""
    client = _start(ros_nodes, rospy_client, *GENERATED, "_max_goal_distance:=3.0")
    try:
        assert _reset(client, seed=4).success
        for _ in range(5):
            client.step(0.5, 0.0)
        # No more commands: 0.5 s timeout = 3 steps of 0.2 s, then it must be at rest.
        poses = [client.step(use_command=False).pose for _ in range(6)]
        last = poses[-2:]
        assert math.hypot(last[1].x - last[0].x, last[1].y - last[0].y) == 0.0
    finally:
        client.close()


@pytest.mark.parametrize(
    ("param", "expected"),
    [
        ("_no_such_parameter:=3", "no_such_parameter"),
        ("_mode:=sideways", "mode"),
        ("_control_period:=-1", "control_period"),
        ("_world_file:=/nonexistent/world.yaml", "world.yaml"),
    ],
)
def test_invalid_parameters_fail_at_start_naming_them(ros_nodes, param, expected):
    process = ros_nodes.rosrun("box2d_sim", "sim_node", param)
    _wait_for(lambda: not process.alive(), 30.0, "sim_node to exit")
    assert process.popen.returncode != 0
    assert expected in process.log()


WALL_WORLD = """
bounds: [-1.0, -2.0, 3.0, 2.0]
obstacles:
  - {type: wall, name: front_wall, start: [0.6, -1.5], end: [0.6, 1.5], thickness: 0.1}
robots:
  - {name: robot, model: MODEL, pose: [0.0, 0.0, 0.0]}
"""


def _write_world(tmp_path, text: str) -> str:
    from box2d_sim.simulation import default_model_file

    path = tmp_path / "test.world.yaml"
    path.write_text(text.replace("MODEL", default_model_file()))
    return str(path)


def test_collision_reported_with_what_was_hit(ros_nodes, rospy_client, tmp_path):
    world = _write_world(tmp_path, WALL_WORLD)
    # Lock-step on a world file: the first world keeps the file's pose (facing the wall).
    client = _start(ros_nodes, rospy_client, f"_world_file:={world}")
    try:
        answers = [client.step(0.6, 0.0) for _ in range(10)]
        hits = [a for a in answers if a.collision]
        assert hits, [(a.pose.x, a.collision) for a in answers]
        assert hits[0].hit == ["front_wall"]
        _wait_for(lambda: client.collisions, 5.0, "~collision message", client.process)
        message = client.collisions[0]
        assert message.robot == "robot" and "front_wall" in message.hit
        assert message.header.stamp == hits[0].stamp
        assert 0.5 < message.points[0].x < 0.6 + 1e-6
        free = [a for a in answers if not a.collision]
        assert free and all(a.pose.x < hits[0].pose.x for a in free)
    finally:
        client.close()


def test_nan_on_cmd_vel_topic_stops_the_robot(ros_nodes, rospy_client, tmp_path):
    world = _write_world(
        tmp_path, WALL_WORLD.replace("0.6, -1.5], end: [0.6", "2.6, -1.5], end: [2.6")
    )
    client = _start(ros_nodes, rospy_client, f"_world_file:={world}")
    try:
        client.step(0.5, 0.0)
        moving = client.step(0.5, 0.0)
        assert moving.pose.x > 0.0
        _wait_for(lambda: client.cmd_pub.get_num_connections() > 0, 10.0, "cmd_vel link")
        client.cmd_pub.publish(client.twist(float("nan"), 0.0))
        _wait_for(lambda: "rejected" in client.process.log(), 10.0, "NaN rejection log")
        # The robot decelerates to a stop under the drive's limits, then stays put.
        poses = [client.step(use_command=False).pose.x for _ in range(6)]
        assert poses[-1] == poses[-2]
        assert client.process.alive()
    finally:
        client.close()


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("obstacles: [ {type: box, center: [1, 1]", "malformed YAML"),
        ("obstacles:\n  - {type: blob, center: [1, 1]}", "unknown obstacle type 'blob'"),
        ("robots:\n  - {name: robot, model: no_such.model.yaml}", "no_such.model.yaml"),
        ("map: missing_map.yaml\n", "missing_map.yaml"),
        ("colour: red\n", "colour"),
    ],
)
def test_bad_world_file_is_a_clear_error(ros_nodes, tmp_path, text, expected):
    world = _write_world(tmp_path, text)
    process = ros_nodes.rosrun("box2d_sim", "sim_node", f"_world_file:={world}")
    _wait_for(lambda: not process.alive(), 30.0, "sim_node to exit")
    assert process.popen.returncode != 0
    assert expected in process.log(), process.log()


@pytest.mark.parametrize(
    ("param", "expected"),
    [
        ("_robot_raduis:=0.3", "sim_node: ~robot_raduis: unknown key"),
        ("_mode:=sideways", "sim_node: ~mode must be 'free_run' or 'lockstep'"),
    ],
)
def test_parameter_errors_name_the_key_as_the_user_typed_it(ros_nodes, param, expected):
    """Finding 7: the messages once read `~.robot_raduis` and `~.~mode`."""
    process = ros_nodes.rosrun("box2d_sim", "sim_node", param)
    _wait_for(lambda: not process.alive(), 30.0, "sim_node to exit")
    log = process.log()
    assert expected in log, log
    assert "~." not in log


@pytest.mark.parametrize(
    "param", ["_num_static_obstacles:=3", "_arena_size:=4.0", "_num_moving_obstacles:=0"]
)
def test_generator_parameters_with_a_world_file_are_named_in_a_warning(
    ros_nodes, rospy_client, tmp_path, param
):
    """Finding 7: they used to be ignored without a word. A warning, not a stop: the ROS
    bridge env keeps one parameter set for both kinds of world."""
    world = _write_world(tmp_path, WALL_WORLD)
    client = _start(ros_nodes, rospy_client, f"_world_file:={world}", param)
    try:
        name = param[1:].split(":=")[0]
        log = client.process.log()
        assert f"~{name}: only read by the scenario generator" in log, log
        assert "ignored with the world file" in log
        assert client.step().success  # and the node serves as usual
    finally:
        client.close()


@pytest.mark.parametrize(
    ("pose", "expected"),
    [("[0.6, 0.0, 0.0]", "in collision"), ("[9.0, 0.0, 0.0]", "outside the world")],
)
def test_a_world_file_start_inside_an_obstacle_or_outside_is_refused(
    ros_nodes, tmp_path, pose, expected
):
    """Finding 7: the file's own robot pose goes through the same check as ~start_pose."""
    world = _write_world(tmp_path, WALL_WORLD.replace("pose: [0.0, 0.0, 0.0]", f"pose: {pose}"))
    process = ros_nodes.rosrun("box2d_sim", "sim_node", f"_world_file:={world}")
    _wait_for(lambda: not process.alive(), 30.0, "sim_node to exit")
    assert process.popen.returncode != 0
    log = process.log()
    assert "the world file's pose of robot 'robot'" in log and expected in log, log


def test_a_reset_start_inside_an_obstacle_is_refused(ros_nodes, rospy_client, tmp_path):
    from geometry_msgs.msg import Pose2D

    world = _write_world(tmp_path, WALL_WORLD)
    client = _start(ros_nodes, rospy_client, f"_world_file:={world}")
    try:
        answer = _reset(client, use_start=True, start_pose=Pose2D(x=0.6, y=0.0, theta=0.0))
        assert not answer.success and "in collision" in answer.message
        assert client.process.alive()
    finally:
        client.close()


@pytest.mark.parametrize("publish", [True, False])
def test_publish_map_odom_tf_switch(ros_nodes, rospy_client, publish):
    """~publish_map_odom_tf:=false leaves map -> odom to amcl or SLAM."""
    from tf2_msgs.msg import TFMessage

    ns = ros_nodes.namespace
    statics: List = []
    sub = rospy_client.Subscriber(f"{ns}/tf_static", TFMessage, statics.append)
    client = _start(ros_nodes, rospy_client, f"_publish_map_odom_tf:={str(publish).lower()}")
    try:
        _wait_for(lambda: statics, 10.0, "tf_static", client.process)
        pairs = {(t.header.frame_id, t.child_frame_id) for m in statics for t in m.transforms}
        assert (("map", "odom") in pairs) == publish
        assert ("base_link", "laser") in pairs
    finally:
        sub.unregister()
        client.close()


def test_launch_files_name_the_nodes_rosrun_starts():
    import subprocess

    def nodes(*args):
        out = subprocess.run(
            ["roslaunch", "--nodes", *args], capture_output=True, text=True, timeout=60
        )
        assert out.returncode == 0, out.stderr
        return sorted(out.stdout.split())

    assert nodes("box2d_sim", "sim.launch") == ["/sim"]
    assert nodes("drl_local_planner", "navigation.launch", "sim:=true") == [
        "/costmap",
        "/planner",
        "/sim",
    ]
