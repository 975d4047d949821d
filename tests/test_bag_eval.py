"""drl_local_planner.bag_eval: bags written in tmp_path the way `rosbag record` writes them,
with the traits of real robots' bags (no goals, clock offsets, bursts, mixed tf and tf2, a
localisation jump, wrong topic types), metrics checked against numbers computed by hand, bad
bags, outputs, replay, and one real recording."""

from __future__ import annotations

import contextlib
import csv
import json
import math
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from drl_local_planner import bag_eval

REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "drl_local_planner" / "models" / "d3qn_untrained.pt"

# Types the Noetic store lacks, from their .msg text (as rosbag stores them).
EXTRA_MSGS = {
    "move_base_msgs/msg/MoveBaseGoal": "geometry_msgs/PoseStamped target_pose",
    "move_base_msgs/msg/MoveBaseResult": "",
    "move_base_msgs/msg/MoveBaseActionGoal": (
        "std_msgs/Header header\nactionlib_msgs/GoalID goal_id\nmove_base_msgs/MoveBaseGoal goal"
    ),
    "move_base_msgs/msg/MoveBaseActionResult": (
        "std_msgs/Header header\nactionlib_msgs/GoalStatus status\n"
        "move_base_msgs/MoveBaseResult result"
    ),
    "map_msgs/msg/OccupancyGridUpdate": (
        "std_msgs/Header header\nint32 x\nint32 y\nuint32 width\nuint32 height\nint8[] data"
    ),
    "tf2_msgs/msg/TFMessage": "geometry_msgs/TransformStamped[] transforms",
    "tf/msg/tfMessage": "geometry_msgs/TransformStamped[] transforms",
    "box2d_sim/msg/Collision": (
        "std_msgs/Header header\nstring robot\nstring[] hit\ngeometry_msgs/Point[] points"
    ),
}


@pytest.fixture(scope="module")
def store():
    typestore = get_typestore(Stores.ROS1_NOETIC)
    for name, text in EXTRA_MSGS.items():
        typestore.register(get_types_from_msg(text, name))
    return typestore


class Msgs:
    """Small message builders over one typestore; `stamp` defaults to the record time."""

    def __init__(self, store) -> None:
        self.s = store
        self.T = store.types

    def time(self, t: float):
        sec = math.floor(t)
        return self.T["builtin_interfaces/msg/Time"](sec=sec, nanosec=round((t - sec) * 1e9))

    def header(self, t: float, frame: str = ""):
        return self.T["std_msgs/msg/Header"](seq=0, stamp=self.time(t), frame_id=frame)

    def pose(self, x: float, y: float, yaw: float = 0.0):
        T = self.T
        return T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](
                x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)
            ),
        )

    def vec(self, x: float = 0.0, y: float = 0.0, z: float = 0.0):
        return self.T["geometry_msgs/msg/Vector3"](x=x, y=y, z=z)

    def twist(self, v: float, w: float = 0.0):
        return self.T["geometry_msgs/msg/Twist"](linear=self.vec(v), angular=self.vec(z=w))

    def odom(self, t: float, x: float, y: float, v: float, yaw: float = 0.0, w: float = 0.0):
        T = self.T
        cov = np.zeros(36, dtype=np.float64)
        return T["nav_msgs/msg/Odometry"](
            header=self.header(t, "odom"),
            child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](
                pose=self.pose(x, y, yaw), covariance=cov
            ),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=self.twist(v, w), covariance=cov
            ),
        )

    def pose_stamped(self, t: float, x: float, y: float, frame: str = "map"):
        return self.T["geometry_msgs/msg/PoseStamped"](
            header=self.header(t, frame), pose=self.pose(x, y)
        )

    def goal_id(self, t: float, goal_id: str):
        return self.T["actionlib_msgs/msg/GoalID"](stamp=self.time(t), id=goal_id)

    def action_goal(self, t: float, goal_id: str, x: float, y: float):
        T = self.T
        return T["move_base_msgs/msg/MoveBaseActionGoal"](
            header=self.header(t),
            goal_id=self.goal_id(t, goal_id),
            goal=T["move_base_msgs/msg/MoveBaseGoal"](target_pose=self.pose_stamped(t, x, y)),
        )

    def action_result(self, t: float, goal_id: str, status: int, text: str = ""):
        T = self.T
        return T["move_base_msgs/msg/MoveBaseActionResult"](
            header=self.header(t),
            status=T["actionlib_msgs/msg/GoalStatus"](
                goal_id=self.goal_id(t, goal_id), status=status, text=text
            ),
            result=T["move_base_msgs/msg/MoveBaseResult"](),
        )

    def scan(self, t: float, ranges):
        return self.T["sensor_msgs/msg/LaserScan"](
            header=self.header(t, "laser"),
            angle_min=-math.pi / 2,
            angle_max=math.pi / 2,
            angle_increment=math.pi / (len(ranges) - 1),
            time_increment=0.0,
            scan_time=0.2,
            range_min=0.05,
            range_max=10.0,
            ranges=np.asarray(ranges, dtype=np.float32),
            intensities=np.zeros(0, dtype=np.float32),
        )

    def collision(self, t: float, x: float, y: float):
        return self.T["box2d_sim/msg/Collision"](
            header=self.header(t, "map"),
            robot="robot",
            hit=["wall"],
            points=[self.T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0)],
        )

    def tf(self, t: float, parent: str, child: str, x: float, y: float, yaw: float = 0.0,
           kind: str = "tf2_msgs/msg/TFMessage"):  # fmt: skip
        T = self.T
        pose = self.pose(x, y, yaw)
        return T[kind](
            transforms=[
                T["geometry_msgs/msg/TransformStamped"](
                    header=self.header(t, parent),
                    child_frame_id=child,
                    transform=T["geometry_msgs/msg/Transform"](
                        translation=self.vec(x, y), rotation=pose.orientation
                    ),
                )
            ]
        )

    def grid(self, t: float, data: np.ndarray, resolution: float, origin, frame: str):
        T = self.T
        height, width = data.shape
        return T["nav_msgs/msg/OccupancyGrid"](
            header=self.header(t, frame),
            info=T["nav_msgs/msg/MapMetaData"](
                map_load_time=self.time(t),
                resolution=resolution,
                width=width,
                height=height,
                origin=self.pose(*origin),
            ),
            data=np.asarray(data, dtype=np.int8).ravel(),
        )

    def update(self, t: float, x: int, y: int, data: np.ndarray):
        height, width = data.shape
        return self.T["map_msgs/msg/OccupancyGridUpdate"](
            header=self.header(t, "odom"),
            x=x,
            y=y,
            width=width,
            height=height,
            data=np.asarray(data, dtype=np.int8).ravel(),
        )

    def plan(self, t: float, points):
        return self.T["nav_msgs/msg/Path"](
            header=self.header(t, "map"), poses=[self.pose_stamped(t, x, y) for x, y in points]
        )


@pytest.fixture(scope="module")
def msgs(store):
    return Msgs(store)


TYPES = {
    "/odom": "nav_msgs/msg/Odometry",
    "/cmd_vel": "geometry_msgs/msg/Twist",
    "/scan": "sensor_msgs/msg/LaserScan",
    "/move_base/goal": "move_base_msgs/msg/MoveBaseActionGoal",
    "/move_base/result": "move_base_msgs/msg/MoveBaseActionResult",
    "/move_base_simple/goal": "geometry_msgs/msg/PoseStamped",
    "/sim/collision": "box2d_sim/msg/Collision",
    "/tf": "tf2_msgs/msg/TFMessage",
    "/tf_static": "tf2_msgs/msg/TFMessage",
    "/map": "nav_msgs/msg/OccupancyGrid",
    "/move_base/local_costmap/costmap": "nav_msgs/msg/OccupancyGrid",
    "/move_base/local_costmap/costmap_updates": "map_msgs/msg/OccupancyGridUpdate",
    "/planner/global_plan": "nav_msgs/msg/Path",
}


def write_bag(path: Path, store, messages, empty=()) -> Path:
    """messages: (topic, record time s, msg); the type is the message's own (so one topic
    may carry two types, as tf and tf2 do on real robots). `empty`: (topic, type) of
    connections without messages."""
    with Writer(path) as writer:
        conns = {}
        for topic, kind in empty:
            conns[topic, kind] = writer.add_connection(topic, kind, typestore=store)
        for topic, t, msg in sorted(messages, key=lambda m: m[1]):
            kind = msg.__msgtype__
            if (topic, kind) not in conns:
                conns[topic, kind] = writer.add_connection(topic, kind, typestore=store)
            raw = store.serialize_ros1(msg, kind)
            writer.write(conns[topic, kind], round(t * 1e9), raw)
    return path


def straight_drive(msgs, t0: float = 0.0, status: int = 3, x0: float = 0.0, offset: float = 0.0):
    """2 m along +x at 0.5 m/s in 4 s: odom at 10 Hz, cmd_vel at 5 Hz, goal and result.

    `offset`: header stamps this many seconds ahead of record time (the robot's clock)."""
    out = []
    for k in range(41):
        t = t0 + 0.1 * k
        out.append(("/odom", t, msgs.odom(t + offset, x0 + 0.05 * k, 0.0, 0.5)))
        if k % 2 == 0:
            out.append(("/scan", t, msgs.scan(t + offset, [1.0] * 19)))
    for k in range(20):
        t = t0 + 0.2 * k
        # w alternates 0, 0.1; one safety stop at t0 + 2.0 (the planner goes on after it).
        v, w = (0.0, 0.0) if k == 10 else (0.5, 0.1 * (k % 2))
        out.append(("/cmd_vel", t, msgs.twist(v, w)))
    out.append(("/cmd_vel", t0 + 4.0, msgs.twist(0.0)))  # move_base's zero on success
    out.append(("/move_base/goal", t0, msgs.action_goal(t0, f"g{t0}", x0 + 2.0, 0.0)))
    out.append(("/move_base/result", t0 + 4.0, msgs.action_result(t0 + 4.0, f"g{t0}", status)))
    return out


def evaluate(path: Path, cfg=None, **topics):
    cfg = cfg or bag_eval.EvalConfig()
    names = bag_eval.TopicConfig(**topics)
    data = bag_eval.read_bag(path, names)
    return bag_eval.evaluate(data, names, cfg)


def png_size(path: Path):
    raw = path.read_bytes()
    assert raw[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", raw[16:24])


# --------------------------------------------------------------------------- pure functions


def test_barn_score_by_hand():
    # OT = 2 m / 2 m/s = 1 s; AT = 4 s lies in [2, 8] -> 1 / 4.
    assert bag_eval.barn_score(True, 2.0, 4.0) == pytest.approx(0.25)
    assert bag_eval.barn_score(True, 2.0, 1.0) == pytest.approx(0.5)  # clipped at 2 OT
    assert bag_eval.barn_score(True, 2.0, 20.0) == pytest.approx(0.125)  # clipped at 8 OT
    assert bag_eval.barn_score(False, 2.0, 4.0) == 0.0
    assert bag_eval.barn_score(True, 2.0, 40.0, speed=0.2) == pytest.approx(0.25)


def test_jerk_of_quadratic_speed_is_constant():
    t = np.linspace(0.0, 2.0, 21)
    assert bag_eval.jerk_rms(t, t**2) == pytest.approx(2.0, abs=1e-6)
    assert bag_eval.jerk_rms(t, 0.5 + 0 * t) == pytest.approx(0.0)
    assert math.isnan(bag_eval.jerk_rms(t[:2], t[:2]))


def test_transform_tree_chains_and_inverts():
    tree = bag_eval.TransformTree(
        {
            "odom": ("map", np.array([-np.inf]), np.array([[1.0, 0.0, math.pi / 2]])),
            "base_link": ("odom", np.array([0.0, 1.0]), np.array([[0, 0, 0], [1.0, 0, 0]])),
        }
    )
    pose = tree.lookup("map", "base_link", np.array([0.5, 2.0]))
    np.testing.assert_allclose(pose[:, :2], [[1.0, 0.0], [1.0, 1.0]], atol=1e-12)
    back = tree.lookup("base_link", "map", np.array([2.0]))
    np.testing.assert_allclose(bag_eval.compose(pose[1:], back), [[0, 0, 0]], atol=1e-12)
    assert tree.lookup("map", "elsewhere", np.array([0.0])) is None


def test_clock_offset_and_bursts_by_hand():
    record = np.arange(10) * 0.1
    assert bag_eval.clock_offset(record + 22.0, record) == pytest.approx(22.0)
    assert math.isnan(bag_eval.clock_offset(np.full(10, np.nan), record))
    # 50 Hz stamps; the recorder gets them 20 at a time, 1.5 ms apart.
    stamps = 0.02 * np.arange(60)
    arrived = 0.4 * (np.arange(60) // 20 + 1) + 0.0015 * (np.arange(60) % 20)
    assert bag_eval.detect_bursts(arrived, stamps) == (3, 20, pytest.approx(0.0285))
    assert bag_eval.detect_bursts(stamps, stamps) == (0, 0, 0.0)


def test_safety_stops_need_the_planner_to_go_on():
    # stop, go on, stop at the end: one safety stop (the last zero is the goal's sign-off)
    v = np.array([0.5, 0.0, 0.0, 0.5, 0.5, 0.0])
    assert bag_eval.safety_stops(v, np.zeros(6)) == 1
    assert bag_eval.safety_stops(np.zeros(3), np.zeros(3)) == 0


# --------------------------------------------------------------------------- goal bags


def test_straight_drive_metrics_by_hand(tmp_path, store, msgs):
    bag = write_bag(tmp_path / "drive.bag", store, straight_drive(msgs))
    result = evaluate(bag)
    (goal,) = result["windows"]
    assert goal.kind == "goal"
    assert goal.outcome == "success" and goal.status.startswith("SUCCEEDED")
    assert goal.duration_s == pytest.approx(4.0)
    assert goal.path_length_m == pytest.approx(2.0)
    assert goal.mean_speed == pytest.approx(0.5)
    assert goal.max_speed == pytest.approx(0.5)
    assert goal.jerk_rms == pytest.approx(0.0, abs=1e-9)
    # w: 0, 0.1, 0, ... over 20 commands, then move_base's 0 at 4.0 s: 20 changes of 0.1 rad/s
    # in the 4.0 s the commands span.
    assert goal.mean_abs_dw_per_s == pytest.approx(20 * 0.1 / 4.0)
    assert goal.safety_stops == 1  # the zero at 2.0 s; the zero at the result is move_base's
    # Laser at the centre (no tf): clearance is the smallest valid range.
    assert goal.min_clearance_m == pytest.approx(1.0)
    assert goal.near_misses == 0 and goal.collisions == 0
    assert goal.reference_length_m == pytest.approx(2.0)
    # OT at the measured top speed 0.5 m/s: 4 s; AT = 4 s is clipped up to 2 OT = 8 s.
    assert goal.barn_score == pytest.approx(0.5)
    assert result["summary"]["success_rate"] == 1.0
    assert any("top speed measured in the bag, 0.500 m/s" in n for n in result["notes"])


def test_next_goals_first_command_is_not_a_safety_stop(tmp_path, store, msgs):
    """move_base's zero at a result, then the next goal's first command at the same time."""
    messages = straight_drive(msgs) + straight_drive(msgs, t0=4.0, x0=2.0)
    goals = evaluate(write_bag(tmp_path / "two.bag", store, messages))["windows"]
    assert [g.safety_stops for g in goals] == [1, 1]  # only the zeros at 2 s and 6 s
    stops = [e.t for g in goals for e in g.events if e.kind == "safety stop"]
    assert stops == pytest.approx([2.0, 6.0])


def test_max_speed_sets_the_barn_reference(tmp_path, store, msgs):
    bag = write_bag(tmp_path / "drive.bag", store, straight_drive(msgs))
    (goal,) = evaluate(bag, bag_eval.EvalConfig(max_speed=2.0))["windows"]
    assert goal.barn_score == pytest.approx(0.25)  # OT = 1 s, AT = 4 s


def test_global_plan_is_the_reference_and_laser_mount_counts(tmp_path, store, msgs):
    extra = [
        ("/planner/global_plan", 0.0, msgs.plan(0.0, [(0, 0), (1, 1), (2, 0)])),
        ("/tf_static", 0.0, msgs.tf(0.0, "base_link", "laser", 0.1, 0.0)),
    ]
    bag = write_bag(tmp_path / "plan.bag", store, straight_drive(msgs) + extra)
    (goal,) = evaluate(bag, bag_eval.EvalConfig(max_speed=2.0))["windows"]
    ot = 2 * math.sqrt(2) / 2.0
    assert goal.reference_length_m == pytest.approx(2 * math.sqrt(2))
    assert goal.barn_score == pytest.approx(ot / np.clip(4.0, 2 * ot, 8 * ot))
    # The straight-ahead return at 1.0 m from a laser 0.1 m forward: 1.1 m from the centre;
    # the side returns (+-90 deg) are at hypot(0.1, 1.0).
    assert goal.min_clearance_m == pytest.approx(math.hypot(0.1, 1.0), abs=1e-6)


def test_collision_message_and_close_scan_are_collisions(tmp_path, store, msgs):
    messages = straight_drive(msgs) + straight_drive(msgs, t0=10.0, x0=5.0)
    messages.append(("/sim/collision", 2.0, msgs.collision(2.0, 1.2, 0.1)))
    messages = [m for m in messages if not (m[0] == "/scan" and m[1] == 12.0)]
    messages.append(("/scan", 12.0, msgs.scan(12.0, [1.0] * 9 + [0.15] + [1.0] * 9)))
    goals = evaluate(write_bag(tmp_path / "hit.bag", store, messages))["windows"]
    assert [g.outcome for g in goals] == ["collision", "collision"]
    assert goals[0].collision_points == [(1.2, 0.1)]
    assert goals[1].min_clearance_m == pytest.approx(0.15, abs=1e-6)
    assert goals[1].collision_points[0][0] == pytest.approx(6.0)  # robot pose at 12 s
    assert all(g.barn_score == 0.0 for g in goals)


def test_aborted_result_and_unfinished_goal(tmp_path, store, msgs):
    """The bag ends before the second goal does: its outcome is unknown ("unfinished"),
    not a failure, so the rates and the BARN score leave it out (it was counted aborted)."""
    messages = straight_drive(msgs, status=4)
    messages.append(("/move_base/goal", 4.0, msgs.action_goal(4.0, "late", 9.0, 0.0)))
    messages.append(("/odom", 6.0, msgs.odom(6.0, 2.0, 0.0, 0.0)))
    result = evaluate(write_bag(tmp_path / "abort.bag", store, messages))
    goals = result["windows"]
    assert [g.outcome for g in goals] == ["aborted", "unfinished"]
    assert goals[0].status.startswith("ABORTED")
    assert goals[1].status == "bag ended" and goals[1].duration_s == pytest.approx(2.0)
    assert math.isnan(goals[1].barn_score) and "unfinished" in goals[1].na["barn_score"]
    summary = result["summary"]
    assert (summary["goals"], summary["unfinished"]) == (1, 1)
    assert (summary["aborted_rate"], summary["success_rate"]) == (1.0, 0.0)
    assert summary["mean_time_s"] == pytest.approx(4.0)  # the aborted goal's alone
    assert "unfinished (bag ended first)" in bag_eval.format_table({"b": result})


def test_only_unfinished_goals_leave_the_rates_n_a(tmp_path, store, msgs):
    messages = [m for m in straight_drive(msgs) if not m[0].startswith("/move_base")]
    messages.append(("/move_base/goal", 1.0, msgs.action_goal(1.0, "far", 9.0, 0.0)))
    result = evaluate(write_bag(tmp_path / "cut.bag", store, messages))
    summary = result["summary"]
    assert [g.outcome for g in result["windows"]] == ["unfinished"]
    assert summary["success_rate"] is None and summary["aborted_rate"] is None
    assert "every goal is unfinished" in summary["na"]["success_rate"]
    # One the bag ends at is reached all the same: a success.
    messages[-1] = ("/move_base/goal", 1.0, msgs.action_goal(1.0, "near", 2.0, 0.0))
    result = evaluate(write_bag(tmp_path / "reached.bag", store, messages))
    assert [g.outcome for g in result["windows"]] == ["success"]


def test_goal_windows_use_the_header_stamps_not_the_record_times(tmp_path, store, msgs):
    """Finding 7: the goal reached the recorder 0.3 s after its stamp and the result 0.4 s
    after the planner sent it, while the robot rolled on 0.2 m. By record time the window
    started and ended late (final distance 0.2 m for a goal the planner had reached); by
    the stamps it is the planner's: 4 s, 2 m, at the goal."""
    drive = straight_drive(msgs, t0=1.0)
    messages = [m for m in drive if not m[0].startswith("/move_base")]
    messages.append(("/move_base/goal", 1.3, msgs.action_goal(1.0, "g", 2.0, 0.0)))
    messages.append(("/move_base/result", 5.4, msgs.action_result(5.0, "g", 3)))
    for k in range(1, 5):  # rolling on after the result
        t = 5.0 + 0.1 * k
        messages.append(("/odom", t, msgs.odom(t, 2.0 + 0.05 * k, 0.0, 0.5)))
    (goal,) = evaluate(write_bag(tmp_path / "late.bag", store, messages))["windows"]
    assert (goal.t_start, goal.t_end) == pytest.approx((1.0, 5.0))
    assert goal.final_distance_m == pytest.approx(0.0, abs=1e-9)
    assert goal.path_length_m == pytest.approx(2.0)
    assert goal.duration_s == pytest.approx(4.0)
    assert goal.outcome == "success"
    # Goals stamped by another clock (a laptop 30 s behind) are aligned like any stream.
    laptop = [
        (topic, t, msgs.action_goal(t - 30.0, "g", 2.0, 0.0) if topic.endswith("goal") else m)
        for topic, t, m in messages
    ]
    (goal,) = evaluate(write_bag(tmp_path / "laptop.bag", store, laptop))["windows"]
    assert (goal.t_start, goal.t_end) == pytest.approx((1.3, 5.0))


def test_move_base_simple_goals_end_at_the_next_goal(tmp_path, store, msgs):
    messages = [m for m in straight_drive(msgs) if not m[0].startswith("/move_base")]
    messages += [
        ("/move_base_simple/goal", 0.0, msgs.pose_stamped(0.0, 1.0, 0.0)),
        ("/move_base_simple/goal", 2.0, msgs.pose_stamped(2.0, 2.1, 0.0)),
    ]
    result = evaluate(write_bag(tmp_path / "simple.bag", store, messages))
    first, second = result["windows"]
    assert (first.t_start, first.t_end) == pytest.approx((0.0, 2.0))
    assert first.path_length_m == pytest.approx(1.0)
    assert first.outcome == "success"  # final distance 0 <= 0.3, no result on this topic
    assert second.outcome == "success" and second.final_distance_m == pytest.approx(0.1)
    assert second.status == "bag ended"


def test_pose_from_tf_when_odometry_is_missing(tmp_path, store, msgs):
    messages = [m for m in straight_drive(msgs) if m[0] != "/odom"]
    messages.append(("/tf_static", 0.0, msgs.tf(0.0, "map", "odom", 1.0, 0.0)))
    for k in range(41):
        messages.append(("/tf", 0.1 * k, msgs.tf(0.1 * k, "odom", "base_link", 0.05 * k, 0.0)))
    bag = write_bag(tmp_path / "tf.bag", store, messages)
    with pytest.raises(bag_eval.BagEvalError, match="topic /odom"):
        evaluate(bag)
    (goal,) = evaluate(bag, pose_from="tf")["windows"]
    assert goal.path_length_m == pytest.approx(2.0)
    assert goal.start_x == pytest.approx(1.0)  # map -> odom offset applied
    assert goal.max_speed == pytest.approx(0.5)


def test_missing_odom_is_a_clear_error_listing_topics(tmp_path, store, msgs, capsys):
    messages = [m for m in straight_drive(msgs) if m[0] != "/odom"]
    bag = write_bag(tmp_path / "noodom.bag", store, messages)
    assert bag_eval.main([str(bag)]) == 2
    err = capsys.readouterr().err
    assert "topic /odom" in err and "/cmd_vel" in err and "/move_base/goal" in err
    assert "Traceback" not in err


def test_truncated_bag_is_a_clear_error_and_salvage_reads_the_intact_part(
    tmp_path, store, msgs, capsys
):
    messages = []
    for k in range(5):  # 5 drives of 4 s, ~0.6 MB of scans each: several 1 MB chunks
        drive = straight_drive(msgs, t0=10.0 * k, x0=3.0 * k)
        for i, (topic, t, _) in enumerate(drive):
            if topic == "/scan":
                drive[i] = ("/scan", t, msgs.scan(t, [1.0] * 14000))
        messages += drive
    bag = write_bag(tmp_path / "full.bag", store, messages)
    cut = tmp_path / "cut.bag"
    cut.write_bytes(bag.read_bytes()[: bag.stat().st_size // 2])
    assert bag_eval.main([str(cut)]) == 2
    err = capsys.readouterr().err
    assert "truncated" in err and "rosbag reindex" in err and "--salvage" in err
    assert "Traceback" not in err
    data = bag_eval.read_bag(cut, salvage=True)
    assert "intact chunks" in data.notes[0]
    assert 0 < len(data.goals) < 5 and len(data.odom) > 0
    # The cut falls in a drive: its goal is there, its result is not. Every drive of the bag
    # succeeded: the one cut off is unfinished, not aborted (finding 7).
    assert len(data.results) == len(data.goals) - 1
    goals = bag_eval.evaluate(data, bag_eval.TopicConfig(), bag_eval.EvalConfig())["windows"]
    assert [g.outcome for g in goals] == ["success"] * (len(goals) - 1) + ["unfinished"]


def test_unindexed_bag_says_so_and_salvage_reads_it_all(tmp_path, store, msgs, capsys):
    bag = write_bag(tmp_path / "full.bag", store, straight_drive(msgs))
    raw = bytearray(bag.read_bytes())
    at = raw.index(b"index_pos=") + len(b"index_pos=")
    raw[at : at + 8] = bytes(8)  # what a killed `rosbag record` leaves: no index yet
    unindexed = tmp_path / "x.bag.active"
    unindexed.write_bytes(bytes(raw))
    assert bag_eval.main([str(unindexed)]) == 2
    assert "not indexed (was rosbag record killed?)" in capsys.readouterr().err
    data = bag_eval.read_bag(unindexed, salvage=True)
    (goal,) = bag_eval.evaluate(data, bag_eval.TopicConfig(), bag_eval.EvalConfig())["windows"]
    assert goal.path_length_m == pytest.approx(2.0) and goal.outcome == "success"


def test_garbage_file_is_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "bad.bag"
    bad.write_bytes(b"not a bag at all\n")
    assert bag_eval.main([str(bad), str(tmp_path / "absent.bag")]) == 2
    assert "bad.bag: cannot read the bag" in capsys.readouterr().err


def test_two_bags_side_by_side_with_csv_json_png(tmp_path, store, msgs, capsys):
    wall = np.zeros((40, 40), dtype=np.int8)
    wall[30:, :] = 100
    a_msgs = [*straight_drive(msgs), ("/map", 0.0, msgs.grid(0.0, wall, 0.1, (-1, -1), "map"))]
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a = write_bag(tmp_path / "a" / "run.bag", store, a_msgs)
    slow = straight_drive(msgs, status=4)
    b = write_bag(tmp_path / "b" / "run.bag", store, slow)
    out = {k: tmp_path / f"out.{k}" for k in ("csv", "json", "png")}
    code = bag_eval.main(
        [str(a), str(b), "--csv", str(out["csv"]), "--json", str(out["json"]), "--png",
         str(out["png"]), "--max-speed", "2"]
    )  # fmt: skip
    assert code == 0
    table = capsys.readouterr().out
    header = table.splitlines()[0]
    assert "a/run.bag" in header and "b/run.bag" in header
    barn = next(line for line in table.splitlines() if line.startswith("BARN score"))
    assert barn.split()[-2:] == ["0.250", "0.000"]
    rows = list(csv.DictReader(out["csv"].open()))
    assert [r["bag"] for r in rows] == ["a/run.bag", "b/run.bag"]
    assert float(rows[0]["path_length_m"]) == pytest.approx(2.0)
    report = json.loads(out["json"].read_text())
    assert [b["summary"]["success_rate"] for b in report["bags"]] == [1.0, 0.0]
    assert png_size(out["png"])[0] > 0


# --------------------------------------------------------------------------- real robots' traits


def teleop_drive(msgs, offset: float = 0.0, odom: str = "/odom", scan: str = "/scan"):
    """A gamepad drive without goals, 0-10 s, odometry at 10 Hz, scans at 5 Hz:

    rest 0-1 s; +x at 0.2 m/s 1-5 s (0.8 m; cmd w +0.1 then -0.1 from 3 s); the operator lets
    go at 5 s (one zero command, then nothing); rest 5-7 s; 0.2 m/s 7-9 s (0.4 m); one zero
    at 9 s; rest to 10 s. Scans at 2 m, except a 0.25 m return at 3 s (driving: a near-miss)
    and 0.1 m at 6 s (at rest: someone reaching for the robot, not a collision).
    `offset`: header stamps this far ahead of record time."""
    out, x = [], 0.0
    for k in range(101):
        t = 0.1 * k
        moving = 10 <= k < 50 or 70 <= k < 90
        out.append((odom, t, msgs.odom(t + offset, x, 0.0, 0.2 if moving else 0.0)))
        x += 0.02 if moving else 0.0
        if k % 2 == 0:
            near = {30: 0.25, 60: 0.1}.get(k)
            ranges = [2.0] * 19 if near is None else [2.0] * 9 + [near] + [2.0] * 9
            out.append((scan, t, msgs.scan(t + offset, ranges)))
        if moving:
            w = 0.0 if k >= 70 else (0.1 if k < 30 else -0.1)
            out.append(("/cmd_vel", t, msgs.twist(0.2, w)))
        elif k in (50, 90):
            out.append(("/cmd_vel", t, msgs.twist(0.0, 0.0)))
    return out


def test_teleop_bag_without_goals_by_hand(tmp_path, store, msgs, capsys):
    """Item 1: the old tool refused this bag (rc 2). Every number below is by hand."""
    bag = write_bag(tmp_path / "teleop.bag", store, teleop_drive(msgs))
    result = evaluate(bag)
    (seg,) = result["windows"]
    assert seg.kind == "segment" and seg.outcome == ""
    assert result["frame"] == "odom"
    assert (seg.t_start, seg.t_end, seg.duration_s) == pytest.approx((0.0, 10.0, 10.0))
    assert seg.path_length_m == pytest.approx(1.2)  # 0.8 + 0.4
    assert seg.mean_speed == pytest.approx(0.12)  # 1.2 m / 10 s
    assert seg.max_speed == pytest.approx(0.2)
    assert seg.time_at_rest_s == pytest.approx(4.0)  # 0-1, 5-7, 9-10 s
    assert seg.moving_speed == pytest.approx(0.2)  # 1.2 m / 6 s moving
    assert seg.stops == 2  # at 5 s and at 9 s (the rest before the first motion is none)
    # |dw|: +0.1 -> -0.1 at 3 s, -0.1 -> 0 at 5 s; the commands span 1..9 s.
    assert seg.mean_abs_dw_per_s == pytest.approx(0.3 / 8.0)
    assert seg.min_clearance_m == pytest.approx(0.1, abs=1e-6)
    assert (seg.near_misses, seg.collisions, seg.contacts) == (1, 0, 1)
    kinds = [(e.kind, round(e.t, 3), round(e.value, 3)) for e in seg.events]
    assert kinds == [("near-miss", 3.0, 0.25), ("contact", 6.0, 0.1)]
    assert (seg.start_x, seg.end_x) == pytest.approx((0.0, 1.2))
    # The operator letting go of the stick is not a safety stop: n/a, with the reason.
    assert math.isnan(seg.safety_stops)
    assert seg.na["safety_stops"].startswith("no goal: the commands are an operator's")
    assert math.isnan(seg.barn_score) and seg.na["barn_score"] == "no goal"
    assert any("no goals (no /move_base/goal or /move_base_simple/goal in the bag)" in n
               for n in result["notes"])  # fmt: skip

    assert bag_eval.main([str(bag)]) == 0
    table = capsys.readouterr().out
    lines = {line.split("  ")[0]: line.split()[-1] for line in table.splitlines()[2:]}
    assert lines["distance (m, odom)"] == "1.20"
    assert lines["stops"] == "2"
    assert lines["time at rest (s)"] == "4.0"
    assert lines["safety stops"] == "n/a"
    assert "success rate" not in table
    assert "safety stops (teleop.bag): n/a, no goal: the commands are an operator's" in table


def test_segments_as_windows_and_cut_at_stops(tmp_path, store, msgs):
    bag = write_bag(tmp_path / "teleop.bag", store, teleop_drive(msgs))
    parts = evaluate(bag, bag_eval.EvalConfig(segments="0:5,5:10"))["windows"]
    assert [(p.t_start, p.t_end) for p in parts] == [(0.0, 5.0), (5.0, 10.0)]
    assert [p.path_length_m for p in parts] == pytest.approx([0.8, 0.4])
    cut = evaluate(bag, bag_eval.EvalConfig(segments="stops:1.5"))
    # Only the 2 s rest at 5-7 s is longer than 1.5 s.
    assert [t for p in cut["windows"] for t in (p.t_start, p.t_end)] == pytest.approx([0, 5, 7, 10])
    assert [p.path_length_m for p in cut["windows"]] == pytest.approx([0.8, 0.4])
    assert "--segments stops:1.5: 2 moving parts between rests > 1.5 s" in cut["notes"]
    with pytest.raises(bag_eval.BagEvalError, match="expected whole, stops:SECONDS"):
        evaluate(bag, bag_eval.EvalConfig(segments="first half"))


def test_clock_offset_is_detected_and_aligned(tmp_path, store, msgs):
    """Item 2: the robot's stamps 22 s ahead of the recorder: same numbers, and a note."""
    plain = evaluate(write_bag(tmp_path / "a.bag", store, teleop_drive(msgs)))
    ahead = evaluate(write_bag(tmp_path / "b.bag", store, teleop_drive(msgs, offset=22.0)))
    assert ahead["clock"]["odom"]["offset_s"] == pytest.approx(22.0)
    assert ahead["clock"]["odom"]["aligned"] and ahead["clock"]["scan"]["aligned"]
    assert not plain["clock"]["odom"]["aligned"]
    assert (
        "clock: /odom header stamps are 22.000 s ahead of record time (median); aligned on it "
        "(detected)" in ahead["notes"]
    )
    a, b = plain["windows"][0], ahead["windows"][0]
    for key in ("path_length_m", "max_speed", "time_at_rest_s", "min_clearance_m",
                "near_misses", "contacts", "stops", "mean_abs_dw_per_s"):  # fmt: skip
        assert getattr(b, key) == pytest.approx(getattr(a, key)), key
    assert [round(e.t, 6) for e in b.events] == [round(e.t, 6) for e in a.events]


def tf_burst_drive(msgs):
    """tf only (no odometry): odom -> base_link at 50 Hz stamps, 0.5 m/s along x for 4 s,
    recorded 20 transforms at a time, 1 ms apart (WiFi), plus the straight drive's goal."""
    out = [m for m in straight_drive(msgs) if m[0] != "/odom"]
    for i in range(200):
        stamp = 0.01 + 0.02 * i  # a stamp of 0 means 'not stamped'
        arrived = 0.4 * (i // 20 + 1) + 0.001 * (i % 20)
        out.append(("/tf", arrived, msgs.tf(stamp, "odom", "base_link", 0.01 * i, 0.0)))
    return out


def test_bursts_are_reported_and_speed_comes_from_stamps(tmp_path, store, msgs):
    """Item 2: differentiating by record time made 10 m/s out of 0.5 m/s."""
    bag = write_bag(tmp_path / "burst.bag", store, tf_burst_drive(msgs))
    result = evaluate(bag, pose_from="tf", global_frame="odom")
    (goal,) = result["windows"]
    assert goal.max_speed == pytest.approx(0.5)
    assert goal.jerk_rms == pytest.approx(0.0, abs=1e-6)
    assert goal.path_length_m == pytest.approx(0.01 * 199)  # poses stamped 0.01 .. 3.99 s
    clock = result["clock"]["tf"]
    assert (clock["bursts"], clock["largest_burst"]) == (10, 20)
    assert clock["largest_burst_ms"] == pytest.approx(19.0)
    assert (
        "bursts: /tf has 10 burst(s), the largest 20 messages within 19 ms; derivatives use "
        "header stamps" in result["notes"]
    )


def test_mixed_tf_and_tf2_on_one_topic(tmp_path, store, msgs, capsys):
    """Item 7: old tf/tfMessage (map -> odom) and tf2 (laser mount) on the same /tf."""
    messages = straight_drive(msgs)
    for k in range(41):
        t = 0.1 * k
        messages.append(("/tf", t, msgs.tf(t, "map", "odom", 1.0, 0.0, kind="tf/msg/tfMessage")))
        messages.append(("/tf", t, msgs.tf(t, "base_link", "laser", 0.1, 0.0)))
    bag = write_bag(tmp_path / "mixed.bag", store, messages)
    (goal,) = evaluate(bag, global_frame="map")["windows"]
    assert (goal.start_x, goal.end_x) == pytest.approx((1.0, 3.0))  # through tf/tfMessage
    assert goal.min_clearance_m == pytest.approx(math.hypot(0.1, 1.0), abs=1e-6)  # tf2 mount
    assert goal.path_length_m == pytest.approx(2.0)
    assert bag_eval.main([str(bag), "--list"]) == 0
    listing = capsys.readouterr().out
    tf_line = next(line for line in listing.splitlines() if line.strip().startswith("/tf "))
    assert (
        "tf/tfMessage, tf2_msgs/TFMessage" in tf_line
        or "tf2_msgs/TFMessage, tf/tfMessage" in tf_line
    )


def test_goals_are_moved_into_the_global_frame(tmp_path, store, msgs):
    """Item 3: a goal in map, evaluated in odom (map -> odom is 1 m along x)."""
    messages = [m for m in straight_drive(msgs) if not m[0].startswith("/move_base")]
    messages.append(("/move_base_simple/goal", 0.0, msgs.pose_stamped(0.0, 3.0, 0.0, "map")))
    messages.append(("/tf_static", 0.0, msgs.tf(0.0, "map", "odom", 1.0, 0.0)))
    bag = write_bag(tmp_path / "frames.bag", store, messages)
    in_odom = evaluate(bag, global_frame="odom")
    (goal,) = in_odom["windows"]
    assert in_odom["frame"] == "odom"
    assert (goal.goal_x, goal.goal_y) == pytest.approx((2.0, 0.0))
    assert goal.final_distance_m == pytest.approx(0.0, abs=1e-9)
    assert goal.outcome == "success"
    (same,) = evaluate(bag)["windows"]  # in the goal's own frame
    assert same.outcome == "success" and same.goal_x == pytest.approx(3.0)


def test_localisation_jump_is_reported_not_driven(tmp_path, store, msgs):
    """Item 3: a 0.3 m correction of map -> odom at 2 s is not 0.3 m of driving."""
    messages = [m for m in straight_drive(msgs) if not m[0].startswith("/move_base")]
    messages.append(("/move_base_simple/goal", 0.0, msgs.pose_stamped(0.0, 2.3, 0.0, "map")))
    for k in range(41):
        t = 0.1 * k
        messages.append(("/tf", t, msgs.tf(t, "map", "odom", 0.3 if t >= 2.0 - 1e-9 else 0.0, 0.0)))
    result = evaluate(write_bag(tmp_path / "jump.bag", store, messages))
    (goal,) = result["windows"]
    assert goal.path_length_m == pytest.approx(2.0)  # in odom; the map path is 2.3 m
    assert goal.mean_speed == pytest.approx(0.5) and goal.mean_speed <= goal.max_speed
    assert goal.loc_jumps == 1 and goal.loc_correction_m == pytest.approx(0.3)
    (jump,) = [e for e in goal.events if e.kind == "jump"]
    assert (jump.t, jump.value, jump.x) == pytest.approx((2.0, 0.3, 1.3))
    assert goal.end_x == pytest.approx(2.3) and goal.outcome == "success"
    assert (
        "localisation: 1 jump(s) > 0.1 m in map; distances are measured in odom" in result["notes"]
    )


def test_wrong_topic_type_is_a_clear_error(tmp_path, store, msgs, capsys):
    """Item 4: the old tool gave a traceback."""
    bag = write_bag(tmp_path / "drive.bag", store, straight_drive(msgs))
    assert bag_eval.main([str(bag), "--odom", "/cmd_vel"]) == 2
    err = capsys.readouterr().err
    assert err == (
        f"bag_eval: error: {bag}: topic /cmd_vel has type geometry_msgs/Twist, expected "
        "nav_msgs/Odometry (is --odom /cmd_vel the right topic? `--list` shows every topic "
        "with its type)\n"
    )
    assert bag_eval.main([str(bag), "--goal-topic", "/odom"]) == 2
    err = capsys.readouterr().err
    assert (
        "topic /odom has type nav_msgs/Odometry, expected move_base_msgs/MoveBaseActionGoal or "
        "geometry_msgs/PoseStamped (is --goal-topic /odom" in err
    )


def test_missing_inputs_are_na_with_the_reason(tmp_path, store, msgs, capsys):
    """Item 4: without cmd_vel and scan the old tool printed safety stops 0, collisions 0."""
    messages = [m for m in straight_drive(msgs) if m[0] not in ("/cmd_vel", "/scan")]
    bag = write_bag(tmp_path / "bare.bag", store, messages)
    (goal,) = evaluate(bag)["windows"]
    for key in ("mean_abs_dw_per_s", "safety_stops", "min_clearance_m", "near_misses",
                "collisions"):  # fmt: skip
        assert math.isnan(getattr(goal, key)), key
    assert goal.na["safety_stops"] == "no /cmd_vel in the bag (--cmd-vel)"
    assert goal.na["min_clearance_m"] == "no /scan in the bag (--scan)"
    assert goal.na["collisions"] == "no /sim/collision in the bag and no /scan in the bag (--scan)"
    assert goal.status == "SUCCEEDED (collisions not measured)"
    assert goal.path_length_m == pytest.approx(2.0)  # what can be measured still is
    assert bag_eval.main([str(bag)]) == 0
    table = capsys.readouterr().out
    row = next(line for line in table.splitlines() if line.startswith("safety stops"))
    assert row.split()[-1] == "n/a"
    assert "collisions (bare.bag): n/a, no /sim/collision in the bag and no /scan" in table


def test_named_topic_that_is_absent_is_an_error(tmp_path, store, msgs, capsys):
    """Item 4: the README's own `--cmd-vel /cmd_vel_mux/input/navi` was silently ignored."""
    bag = write_bag(tmp_path / "drive.bag", store, straight_drive(msgs))
    assert bag_eval.main([str(bag), "--cmd-vel", "/cmd_vel_mux/input/navi"]) == 2
    err = capsys.readouterr().err
    assert (
        "topic /cmd_vel_mux/input/navi (velocity commands, from --cmd-vel) is not in the bag; "
        "its topics are:\n  /cmd_vel (geometry_msgs/Twist)\n" in err
    )


def test_goal_topic_without_goals_falls_back_to_segments(tmp_path, store, msgs):
    """Item 4: a goal topic with no goal in it gave an empty table with rc 0."""
    empty = [("/move_base_simple/goal", "geometry_msgs/msg/PoseStamped")]
    bag = write_bag(tmp_path / "empty.bag", store, teleop_drive(msgs), empty=empty)
    result = evaluate(bag, goal="/move_base_simple/goal")
    (seg,) = result["windows"]
    assert seg.kind == "segment" and seg.path_length_m == pytest.approx(1.2)
    assert (
        "no goals (/move_base_simple/goal has no goal messages): the whole bag is one segment "
        "(see --segments)" in result["notes"]
    )


def test_list_prints_topics_rates_and_the_flags_to_use(tmp_path, store, msgs, capsys):
    bag = write_bag(tmp_path / "robot.bag", store,
                    teleop_drive(msgs, odom="/wheel_odom", scan="/base_scan"))  # fmt: skip
    assert bag_eval.main([str(bag), "--list"]) == 0
    out = capsys.readouterr().out.splitlines()
    odom = next(line for line in out if line.strip().startswith("/wheel_odom"))
    assert odom.split()[1:] == ["nav_msgs/Odometry", "101", "10.0", "Hz"]
    scan = next(line for line in out if line.strip().startswith("/base_scan"))
    assert scan.split()[1:] == ["sensor_msgs/LaserScan", "51", "5.0", "Hz"]
    assert "  no goal topic: each bag is evaluated as segments (--segments)" in out
    assert out[-1] == "suggested: bag_eval robot.bag --odom /wheel_odom --scan /base_scan"


def test_footprint_radius_is_not_the_collision_distance(tmp_path, store, msgs):
    """Item 5: one 0.15 m return while driving, judged with two settings."""
    messages = [m for m in straight_drive(msgs) if not (m[0] == "/scan" and m[1] == 2.0)]
    messages.append(("/scan", 2.0, msgs.scan(2.0, [1.0] * 9 + [0.15] + [1.0] * 9)))
    bag = write_bag(tmp_path / "close.bag", store, messages)
    (default,) = evaluate(bag)["windows"]  # collision distance = footprint radius 0.2
    assert (default.collisions, default.near_misses, default.outcome) == (1, 0, "collision")
    cfg = bag_eval.EvalConfig(footprint_radius=0.3, collision_distance=0.1)
    (wide,) = evaluate(bag, cfg)["windows"]
    assert (wide.collisions, wide.near_misses, wide.outcome) == (0, 1, "success")
    args = bag_eval.build_parser().parse_args(
        [str(bag), "--footprint-radius", "0.3", "--collision-distance", "0.1"]
    )
    parsed = bag_eval.eval_config(args)
    assert (parsed.footprint_radius, parsed.hit_distance()) == (0.3, 0.1)
    planner = bag_eval.make_core(None, parsed.footprint_radius, 0.2, "dwa")
    assert planner.safety.cfg.footprint_radius == 0.3


def test_a_hand_beside_a_driving_robot_is_a_contact_not_a_collision(tmp_path, store, msgs):
    """Picked up mid-run: a 0.1 m return at +90 degrees while driving along +x; the same
    return straight ahead is a collision."""
    beside = [1.0] * 18 + [0.1]  # the last beam is at +90 degrees
    ahead = [1.0] * 9 + [0.1] + [1.0] * 9
    outcomes = []
    for name, ranges in (("beside", beside), ("ahead", ahead)):
        messages = [m for m in straight_drive(msgs) if not (m[0] == "/scan" and m[1] == 3.0)]
        messages.append(("/scan", 3.0, msgs.scan(3.0, ranges)))
        (goal,) = evaluate(write_bag(tmp_path / f"{name}.bag", store, messages))["windows"]
        outcomes.append((goal.collisions, goal.contacts, goal.outcome))
    assert outcomes == [(0, 1, "success"), (1, 0, "collision")]


def test_dw_per_second_does_not_depend_on_the_command_rate(tmp_path, store, msgs):
    """Item 7: a square wave of +-0.1 rad/s (1 s halves) sent at 5 Hz and at 20 Hz."""
    values = []
    for rate in (5, 20):
        messages = [m for m in straight_drive(msgs) if m[0] != "/cmd_vel"]
        for k in range(4 * rate + 1):
            t = k / rate
            w = 0.1 if math.floor(t + 1e-9) % 2 == 0 else -0.1
            messages.append(("/cmd_vel", t, msgs.twist(0.5, w if t < 4.0 - 1e-9 else -0.1)))
        (goal,) = evaluate(write_bag(tmp_path / f"r{rate}.bag", store, messages))["windows"]
        values.append(goal.mean_abs_dw_per_s)
    assert values == pytest.approx([3 * 0.2 / 4.0] * 2)


def test_report_folder_has_a_png_per_window_and_a_markdown_page(tmp_path, store, msgs, capsys):
    """Item 6: summary.md beside the CSV and JSON, one multi-panel PNG per segment/goal."""
    bag = write_bag(tmp_path / "teleop.bag", store, teleop_drive(msgs))
    out = tmp_path / "report"
    assert bag_eval.main([str(bag), "--report", str(out), "--segments", "0:5,5:10"]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "metrics.json", "overview.png", "summary.md", "teleop_segment0.png",
        "teleop_segment1.png", "windows.csv",
    ]  # fmt: skip
    width, height = png_size(out / "teleop_segment0.png")
    assert width > 900 and height > 600
    page = (out / "summary.md").read_text()
    assert "| distance (m, odom) | 1.20 |" in page
    assert "| safety stops | n/a |" in page
    assert "- segment 0: near-miss at 3.00 s, (0.40, 0.00), clearance 0.250 m" in page
    assert "- segment 1: contact at 6.00 s, (0.80, 0.00), clearance 0.100 m" in page
    assert "![teleop_segment1.png](teleop_segment1.png)" in page
    rows = list(csv.DictReader((out / "windows.csv").open()))
    assert [float(r["path_length_m"]) for r in rows] == pytest.approx([0.8, 0.4])
    assert rows[0]["safety_stops"] == "n/a"
    report = json.loads((out / "metrics.json").read_text())
    assert report["bags"][0]["windows"][0]["na"]["safety_stops"].startswith("no goal")


def test_overview_gives_each_frame_its_own_panel(tmp_path, store, msgs):
    """Item 6 (8 of the issue): two bags in different frames never share axes."""
    teleop = evaluate(write_bag(tmp_path / "t.bag", store, teleop_drive(msgs)))
    drive = evaluate(write_bag(tmp_path / "d.bag", store, straight_drive(msgs)))
    assert (teleop["frame"], drive["frame"]) == ("odom", "map")
    bag_eval.plot_png(tmp_path / "one.png", {"t": teleop})
    bag_eval.plot_png(tmp_path / "two.png", {"t": teleop, "d": drive})
    assert png_size(tmp_path / "two.png")[0] > 1.8 * png_size(tmp_path / "one.png")[0]


# --------------------------------------------------------------------------- replay


def replay_bag(msgs, offset: float = 0.0):
    """The straight drive with a free local costmap that turns lethal everywhere at 2.1 s;
    `offset`: the robot's stamps (odometry, costmap) this far ahead of record time."""
    free = np.zeros((60, 60), dtype=np.int8)
    messages = [m for m in straight_drive(msgs, offset=offset) if m[0] != "/move_base/result"]
    messages.append(("/move_base/local_costmap/costmap", 0.0, msgs.grid(offset, free, 0.1,
                     (-2.0, -3.0), "odom")))  # fmt: skip
    for k in range(40):
        t = 0.1 * k
        patch = np.full((60, 60), 100 if t > 2.05 else 0, dtype=np.int8)
        messages.append(
            ("/move_base/local_costmap/costmap_updates", t, msgs.update(t + offset, 0, 0, patch))
        )
    return messages


def replay_rows(bag: Path, planner=None, cfg=None):
    cfg = cfg or bag_eval.EvalConfig()
    names = bag_eval.TopicConfig()
    data = bag_eval.read_bag(bag, names, replay_inputs=True)
    result = bag_eval.evaluate(data, names, cfg)
    ctx = result["context"]
    spans, _ = bag_eval.windows(data, ctx.traj, ctx.tree, cfg, ctx.tb)
    return bag_eval.replay(planner or bag_eval.make_core(str(MODEL), 0.2, 0.2), ctx, spans)


def test_replay_follows_costmap_updates(tmp_path, store, msgs):
    rows = replay_rows(write_bag(tmp_path / "r.bag", store, replay_bag(msgs)))
    assert len(rows) == 20  # the recorded commands in the goal window (it ends at 4.0 s)
    early = [r for r in rows if r["t"] < 2.0]
    late = [r for r in rows if r["t"] > 2.2]
    assert not any(r["safety_stop"] for r in early)
    assert all(r["safety_stop"] and (r["our_v"], r["our_w"]) == (0.0, 0.0) for r in late)
    summary = bag_eval.replay_summary(rows)
    assert summary["steps"] == 20 and 0.0 < summary["safety_stop_rate"] < 1.0
    assert 0.0 <= summary["stop_go_agreement"] <= 1.0


def test_replay_aligns_a_clock_offset(tmp_path, store, msgs):
    """Item 2 (replay): with the robot 22 s ahead the old replay stopped at every step."""
    plain = replay_rows(write_bag(tmp_path / "a.bag", store, replay_bag(msgs)))
    ahead_bag = write_bag(tmp_path / "b.bag", store, replay_bag(msgs, offset=22.0))
    ahead = replay_rows(ahead_bag)
    key = [(r["t"], r["our_v"], r["our_w"], r["safety_stop"]) for r in plain]
    assert [(r["t"], r["our_v"], r["our_w"], r["safety_stop"]) for r in ahead] == key
    # Without the alignment (what the old tool did) every step is a stop.
    unaligned = replay_rows(ahead_bag, cfg=bag_eval.EvalConfig(clock_tolerance=100.0))
    assert all(r["safety_stop"] for r in unaligned)


def test_replay_through_another_planner(tmp_path, store, msgs, capsys):
    bag = write_bag(tmp_path / "r.bag", store, replay_bag(msgs))
    steps = tmp_path / "steps.csv"
    assert bag_eval.main([str(bag), "--replay-planner", "dwa", "--replay-csv", str(steps)]) == 0
    assert "replay steps" in capsys.readouterr().out
    rows = list(csv.DictReader(steps.open()))
    assert len(rows) == 20
    late = [r for r in rows if float(r["t"]) > 2.2]
    # Everything lethal from 2.1 s: DWA finds no arc and turns in place, which the stop zone
    # lets a round robot in contact do (its footprint covers no new cell); it never drives.
    assert late and all(float(r["our_v"]) == 0.0 for r in late)
    assert all(r["safety_stop"] == "True" or float(r["our_w"]) != 0.0 for r in late)


def test_replay_needs_the_costmap(tmp_path, store, msgs, capsys):
    bag = write_bag(tmp_path / "nocm.bag", store, straight_drive(msgs))
    assert bag_eval.main([str(bag), "--replay", str(MODEL)]) == 2
    assert "topic /move_base/local_costmap/costmap" in capsys.readouterr().err


def test_module_and_rosrun_entry_points(tmp_path, store, msgs):
    bag = write_bag(tmp_path / "teleop.bag", store, teleop_drive(msgs))
    for cmd in (
        [sys.executable, "-m", "drl_local_planner.bag_eval"],
        [sys.executable, str(REPO / "drl_local_planner/scripts/bag_eval")],
    ):
        done = subprocess.run([*cmd, str(bag)], capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        assert "distance (m, odom)" in done.stdout


# --------------------------------------------------------------------------- a real recording


@pytest.mark.ros
def test_bag_recorded_by_rosbag_record(tmp_path, ros_nodes, rospy_client):
    from geometry_msgs.msg import PoseStamped, Twist

    ns = ros_nodes.namespace
    sim = ros_nodes.rosrun("box2d_sim", "sim_node", "_real_time_factor:=2.0")
    bag = tmp_path / "x.bag"
    recorder = subprocess.Popen(
        ["rosbag", "record", "-O", str(bag), f"{ns}/odom", f"{ns}/cmd_vel",
         f"{ns}/move_base_simple/goal"],
        env=ros_nodes.graph.env, cwd=tmp_path, start_new_session=True,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    cmd = rospy_client.Publisher(f"{ns}/cmd_vel", Twist, queue_size=1)
    goal = rospy_client.Publisher(
        f"{ns}/move_base_simple/goal", PoseStamped, queue_size=1, latch=True
    )
    try:
        deadline = time.monotonic() + 30.0
        while cmd.get_num_connections() < 2 or goal.get_num_connections() < 1:
            assert sim.alive(), sim.log()
            assert recorder.poll() is None, "rosbag record exited"
            assert time.monotonic() < deadline, "rosbag record / sim_node never subscribed"
            time.sleep(0.05)
        time.sleep(0.5)
        target = PoseStamped()
        target.header.frame_id = "map"
        target.pose.position.x, target.pose.orientation.w = 2.0, 1.0
        goal.publish(target)
        drive = Twist()
        drive.linear.x = 0.3
        for _ in range(30):  # 3 s wall at 10 Hz
            cmd.publish(drive)
            time.sleep(0.1)
        cmd.publish(Twist())
        time.sleep(0.3)
    finally:
        # SIGINT to the whole group: Debian's `rosbag` wrapper may exit before the recorder
        # it started has closed (indexed) the bag, so wait for every member to be gone.
        import os

        from drl_local_planner.processes import group_members

        with contextlib.suppress(ProcessLookupError):
            os.killpg(recorder.pid, signal.SIGINT)
        deadline = time.monotonic() + 15.0
        while group_members(recorder.pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(recorder.pid, signal.SIGKILL)
        recorder.wait(timeout=5.0)
        cmd.unregister()
        goal.unregister()
    assert bag.is_file(), "rosbag record left no closed bag"
    result = evaluate(bag, odom=f"{ns}/odom", cmd_vel=f"{ns}/cmd_vel",
                      goal=f"{ns}/move_base_simple/goal")  # fmt: skip
    (measured,) = result["windows"]
    assert measured.path_length_m > 0.3
    assert measured.max_speed == pytest.approx(0.3, abs=0.05)
