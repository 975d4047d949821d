"""training.bag_eval: bags written in tmp_path the way `rosbag record` writes them, metrics
checked against numbers computed by hand, bad bags, outputs, replay, and one real recording."""

from __future__ import annotations

import contextlib
import csv
import json
import math
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from training import bag_eval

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
    """Small message builders over one typestore."""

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

    def odom(self, t: float, x: float, y: float, v: float, yaw: float = 0.0):
        T = self.T
        cov = np.zeros(36, dtype=np.float64)
        return T["nav_msgs/msg/Odometry"](
            header=self.header(t, "odom"),
            child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](
                pose=self.pose(x, y, yaw), covariance=cov
            ),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=self.twist(v), covariance=cov),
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

    def tf(self, t: float, parent: str, child: str, x: float, y: float, yaw: float = 0.0):
        T = self.T
        pose = self.pose(x, y, yaw)
        return T["tf2_msgs/msg/TFMessage"](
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


def write_bag(path: Path, store, messages) -> Path:
    """messages: (topic, record time s, msg); connections carry the msg definitions."""
    with Writer(path) as writer:
        conns = {}
        for topic, t, msg in sorted(messages, key=lambda m: m[1]):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, TYPES[topic], typestore=store)
            raw = store.serialize_ros1(msg, TYPES[topic])
            writer.write(conns[topic], round(t * 1e9), raw)
    return path


def straight_drive(msgs, t0: float = 0.0, status: int = 3, x0: float = 0.0):
    """2 m along +x at 0.5 m/s in 4 s: odom at 10 Hz, cmd_vel at 5 Hz, goal and result."""
    out = []
    for k in range(41):
        t = t0 + 0.1 * k
        out.append(("/odom", t, msgs.odom(t, x0 + 0.05 * k, 0.0, 0.5)))
        if k % 2 == 0:
            out.append(("/scan", t, msgs.scan(t, [1.0] * 19)))
    for k in range(20):
        t = t0 + 0.2 * k
        # w alternates 0, 0.1 (|dw| = 0.1 per step); one safety stop at t0 + 2.0.
        v, w = (0.0, 0.0) if k == 10 else (0.5, 0.1 * (k % 2))
        out.append(("/cmd_vel", t, msgs.twist(v, w)))
    out.append(("/cmd_vel", t0 + 4.0, msgs.twist(0.0)))  # move_base's zero on success
    out.append(("/move_base/goal", t0, msgs.action_goal(t0, f"g{t0}", x0 + 2.0, 0.0)))
    out.append(("/move_base/result", t0 + 4.0, msgs.action_result(t0 + 4.0, f"g{t0}", status)))
    return out


def evaluate(path: Path, **topics):
    names = bag_eval.TopicConfig(**topics)
    data = bag_eval.read_bag(path, names)
    return bag_eval.evaluate(data, names, bag_eval.EvalConfig())


# --------------------------------------------------------------------------- pure functions


def test_barn_score_by_hand():
    # OT = 2 m / 2 m/s = 1 s; AT = 4 s lies in [2, 8] -> 1 / 4.
    assert bag_eval.barn_score(True, 2.0, 4.0) == pytest.approx(0.25)
    assert bag_eval.barn_score(True, 2.0, 1.0) == pytest.approx(0.5)  # clipped at 2 OT
    assert bag_eval.barn_score(True, 2.0, 20.0) == pytest.approx(0.125)  # clipped at 8 OT
    assert bag_eval.barn_score(False, 2.0, 4.0) == 0.0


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


# --------------------------------------------------------------------------- bags


def test_straight_drive_metrics_by_hand(tmp_path, store, msgs):
    bag = write_bag(tmp_path / "drive.bag", store, straight_drive(msgs))
    result = evaluate(bag)
    (goal,) = result["goals"]
    assert goal.outcome == "success" and goal.status.startswith("SUCCEEDED")
    assert goal.time_s == pytest.approx(4.0)
    assert goal.path_length_m == pytest.approx(2.0)
    assert goal.mean_speed == pytest.approx(0.5)
    assert goal.max_speed == pytest.approx(0.5)
    assert goal.jerk_rms == pytest.approx(0.0, abs=1e-9)
    assert goal.mean_abs_dw == pytest.approx(0.1)
    assert goal.safety_stops == 1  # the zero at 2.0 s; the zero at the result is move_base's
    # Laser at the centre (no tf): clearance is the smallest valid range.
    assert goal.min_clearance_m == pytest.approx(1.0)
    assert goal.reference_length_m == pytest.approx(2.0)
    assert goal.barn_score == pytest.approx(0.25)
    assert result["summary"]["success_rate"] == 1.0


def test_global_plan_is_the_reference_and_laser_mount_counts(tmp_path, store, msgs):
    extra = [
        ("/planner/global_plan", 0.0, msgs.plan(0.0, [(0, 0), (1, 1), (2, 0)])),
        ("/tf_static", 0.0, msgs.tf(0.0, "base_link", "laser", 0.1, 0.0)),
    ]
    bag = write_bag(tmp_path / "plan.bag", store, straight_drive(msgs) + extra)
    (goal,) = evaluate(bag)["goals"]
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
    goals = evaluate(write_bag(tmp_path / "hit.bag", store, messages))["goals"]
    assert [g.outcome for g in goals] == ["collision", "collision"]
    assert goals[0].collision_points == [(1.2, 0.1)]
    assert goals[1].min_clearance_m == pytest.approx(0.15, abs=1e-6)
    assert goals[1].collision_points[0][0] == pytest.approx(6.0)  # robot pose at 12 s
    assert all(g.barn_score == 0.0 for g in goals)


def test_aborted_result_and_unfinished_goal(tmp_path, store, msgs):
    messages = straight_drive(msgs, status=4)
    messages.append(("/move_base/goal", 4.0, msgs.action_goal(4.0, "late", 9.0, 0.0)))
    messages.append(("/odom", 6.0, msgs.odom(6.0, 2.0, 0.0, 0.0)))
    goals = evaluate(write_bag(tmp_path / "abort.bag", store, messages))["goals"]
    assert [g.outcome for g in goals] == ["aborted", "aborted"]
    assert goals[0].status.startswith("ABORTED")
    assert goals[1].status == "bag ended" and goals[1].time_s == pytest.approx(2.0)


def test_move_base_simple_goals_end_at_the_next_goal(tmp_path, store, msgs):
    messages = [m for m in straight_drive(msgs) if not m[0].startswith("/move_base")]
    messages += [
        ("/move_base_simple/goal", 0.0, msgs.pose_stamped(0.0, 1.0, 0.0)),
        ("/move_base_simple/goal", 2.0, msgs.pose_stamped(2.0, 2.1, 0.0)),
    ]
    result = evaluate(write_bag(tmp_path / "simple.bag", store, messages))
    first, second = result["goals"]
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
    (goal,) = evaluate(bag, pose_from="tf")["goals"]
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
    (goal,) = bag_eval.evaluate(data, bag_eval.TopicConfig(), bag_eval.EvalConfig())["goals"]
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
         str(out["png"])]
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
    assert out["png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_replay_follows_costmap_updates(tmp_path, store, msgs):
    free = np.zeros((60, 60), dtype=np.int8)
    messages = [m for m in straight_drive(msgs) if m[0] != "/move_base/result"]
    messages.append(("/move_base/local_costmap/costmap", 0.0, msgs.grid(0.0, free, 0.1,
                     (-2.0, -3.0), "odom")))  # fmt: skip
    # Lethal everywhere from 2.1 s on: every motion touches it, the stop zone must stop.
    for k in range(40):
        t = 0.1 * k
        patch = np.full((60, 60), 100 if t > 2.05 else 0, dtype=np.int8)
        messages.append(
            ("/move_base/local_costmap/costmap_updates", t, msgs.update(t, 0, 0, patch))
        )
    names = bag_eval.TopicConfig()
    data = bag_eval.read_bag(
        write_bag(tmp_path / "r.bag", store, messages), names, replay_inputs=True
    )
    core = bag_eval.make_core(str(MODEL), 0.2, 0.2)
    rows = bag_eval.replay(core, data, names)
    assert len(rows) == 20  # the recorded commands in the goal window (it ends at 4.0 s)
    early = [r for r in rows if r["t"] < 2.0]
    late = [r for r in rows if r["t"] > 2.2]
    assert not any(r["safety_stop"] for r in early)
    assert all(r["safety_stop"] and (r["our_v"], r["our_w"]) == (0.0, 0.0) for r in late)
    summary = bag_eval.replay_summary(rows)
    assert summary["steps"] == 20 and 0.0 < summary["safety_stop_rate"] < 1.0
    assert 0.0 <= summary["stop_go_agreement"] <= 1.0


def test_replay_needs_the_costmap(tmp_path, store, msgs, capsys):
    bag = write_bag(tmp_path / "nocm.bag", store, straight_drive(msgs))
    assert bag_eval.main([str(bag), "--replay", str(MODEL)]) == 2
    assert "topic /move_base/local_costmap/costmap" in capsys.readouterr().err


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
    (measured,) = result["goals"]
    assert measured.path_length_m > 0.3
    assert measured.max_speed == pytest.approx(0.3, abs=0.05)
