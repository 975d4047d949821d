"""Evaluate navigation runs from ROS 1 bags: per-goal outcomes, motion quality, BARN score.

    python -m training.bag_eval BAG [BAG ...] [--csv OUT.csv] [--json OUT.json] [--png OUT.png]
    python -m training.bag_eval run.bag --replay MODEL.pt --replay-csv steps.csv

A pipeline of pure functions: ``read_bag`` (the only stage that opens files) turns messages
into numpy arrays (``BagData``); ``goal_windows`` cuts the run into goals; ``goal_metrics``
measures one goal; ``summarize`` and ``format_table`` aggregate; ``replay`` feeds the recorded
inputs through ``LocalPlannerCore`` and compares with the recorded commands.

Metric definitions (times are bag record times unless said otherwise):

* goal window: from the goal message to its action result (matched by goal id), else to the
  next goal (a new goal preempts), else to the bag end. With ``move_base_simple/goal`` the
  window always ends at the next goal or the bag end.
* outcome, first that applies: ``collision`` (a collision message in the window, or the scan
  clearance below ``--collision-distance``); ``timeout`` (window longer than ``--time-limit``,
  BARN's 100 s); ``success`` (result status SUCCEEDED when the goal has a result, else final
  distance <= ``--goal-tolerance``); ``aborted`` (everything else: aborted, preempted,
  rejected, or the bag ended first).
* path length: sum of the distances between consecutive poses in the window.
* mean speed: path length / time; max speed: largest |twist| of the odometry (finite
  differences of the pose when the pose comes from tf).
* mean |dw|: mean absolute change of cmd_vel's angular.z between consecutive commands.
* jerk: RMS of d^3(distance)/dt^3, i.e. the second derivative of the odometry speed, taken
  with ``numpy.gradient`` on the odometry header stamps (record times if the stamps are
  not increasing).
* clearance: distance from the robot centre (base frame origin) to the nearest valid scan
  return (finite, inside [range_min, range_max]), with the laser's mounting pose from tf
  when the bag has it (else the laser is taken to sit at the centre). For a round robot,
  clearance < robot radius means the obstacle is inside the footprint: the default
  ``--collision-distance`` is the robot radius, 0.2 m.
* safety stops: commands that are exactly zero while the previous one was not, inside the
  goal window; the last 0.1 s before the window's end is left out because move_base
  publishes zero on success and abort.
* BARN score: success * OT / clip(AT, 2 OT, 8 OT), OT = reference length / 2 m/s, AT = time;
  the reference is the first global plan published in the window, else the straight line
  from the start pose to the goal.
"""

from __future__ import annotations

import argparse
import bz2
import contextlib
import csv
import io
import json
import math
import struct
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple

import numpy as np

__all__ = [
    "BagData",
    "BagEvalError",
    "EvalConfig",
    "GoalMetrics",
    "GoalWindow",
    "TopicConfig",
    "TransformTree",
    "format_table",
    "goal_metrics",
    "goal_windows",
    "main",
    "plot_png",
    "read_bag",
    "replay",
    "replay_summary",
    "summarize",
    "write_csv",
    "write_json",
]

SUCCEEDED = 3
STATUS_NAMES = {
    0: "PENDING",
    1: "ACTIVE",
    2: "PREEMPTED",
    3: "SUCCEEDED",
    4: "ABORTED",
    5: "REJECTED",
    6: "PREEMPTING",
    7: "RECALLING",
    8: "RECALLED",
    9: "LOST",
}
_END_MARGIN = 0.1
"""Seconds before a goal's end where a zero command is move_base's sign-off, not a stop."""


class BagEvalError(Exception):
    """A bag that cannot be evaluated as asked; the message says why and what to do."""


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class TopicConfig:
    """Topic names; an empty goal topic means: /move_base/goal, else /move_base_simple/goal."""

    odom: str = "/odom"
    cmd_vel: str = "/cmd_vel"
    goal: str = ""
    result: str = ""
    """Action result topic; empty = the goal topic with its last part replaced by `result`."""
    scan: str = "/scan"
    costmap: str = "/move_base/local_costmap/costmap"
    costmap_updates: str = ""
    """Empty = the costmap topic + `_updates`."""
    collision: str = "/sim/collision"
    map: str = "/map"
    plan: str = "/planner/global_plan"
    tf: str = "/tf"
    tf_static: str = "/tf_static"
    pose_from: str = "odom"
    """`odom` (odometry, moved into the goal frame with tf when the bag has the link) or `tf`."""
    base_frame: str = "base_link"
    global_frame: str = ""
    """Frame of the metrics and the plot; empty = the first goal's frame (else `map`)."""

    def updates_topic(self) -> str:
        return self.costmap_updates or self.costmap + "_updates"


@dataclass(frozen=True)
class EvalConfig:
    goal_tolerance: float = 0.3
    """Metres from the goal that count as reached when the bag has no action result."""
    collision_distance: float = 0.2
    """A scan clearance below this (the robot radius) counts as a collision."""
    time_limit: float = 100.0
    """Seconds after which a goal counts as a timeout (BARN: 100 s)."""
    reference_speed: float = 2.0
    """m/s of BARN's optimal time OT."""


# --------------------------------------------------------------------------- data


@dataclass
class Series:
    """Time-stamped rows: ``t`` (record time, s) and named columns of the same length."""

    t: np.ndarray
    columns: Dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.t)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def window(self, t0: float, t1: float) -> Series:
        keep = (self.t >= t0) & (self.t <= t1)
        return Series(self.t[keep], {k: v[keep] for k, v in self.columns.items()})


def _series(rows: List[Tuple[float, ...]], names: Sequence[str]) -> Series:
    data = np.asarray(rows, dtype=np.float64).reshape(-1, len(names) + 1)
    order = np.argsort(data[:, 0], kind="stable")
    data = data[order]
    return Series(data[:, 0], {n: data[:, i + 1] for i, n in enumerate(names)})


@dataclass
class GridData:
    t: float
    stamp: float
    frame: str
    resolution: float
    origin: Tuple[float, float]
    data: np.ndarray
    """int8 (height, width), row 0 at the lowest y."""


@dataclass
class GridPatch:
    t: float
    stamp: float
    x: int
    y: int
    data: np.ndarray
    """int8 (height, width)."""


@dataclass
class GoalMsg:
    t: float
    goal_id: str
    xy: Tuple[float, float]
    frame: str


@dataclass
class ResultMsg:
    t: float
    goal_id: str
    status: int
    text: str


class TransformTree:
    """2-D tf tree from the bag: latest transform at or before a time (the first one before).

    ``edges[child] = (parent, t, x, y, yaw)`` with arrays sorted by t; static transforms
    have a single row at t = -inf.
    """

    def __init__(self, edges: Mapping[str, Tuple[str, np.ndarray, np.ndarray]]) -> None:
        self.edges = dict(edges)

    def _to_root(self, frame: str, t: np.ndarray) -> Tuple[str, np.ndarray]:
        pose = np.zeros((len(t), 3))
        seen = {frame}
        while frame in self.edges:
            parent, times, values = self.edges[frame]
            index = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 1)
            pose = compose(values[index], pose)
            frame = parent
            if frame in seen:
                break
            seen.add(frame)
        return frame, pose

    def can(self, target: str, source: str) -> bool:
        probe = np.zeros(1)
        return (
            target == source or self._to_root(target, probe)[0] == self._to_root(source, probe)[0]
        )

    def lookup(self, target: str, source: str, t: np.ndarray) -> Optional[np.ndarray]:
        """(N, 3) poses of `source` in `target` at times t, or None when not connected."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        if target == source:
            return np.zeros((len(t), 3))
        root_a, target_in_root = self._to_root(target, t)
        root_b, source_in_root = self._to_root(source, t)
        if root_a != root_b:
            return None
        return compose(invert(target_in_root), source_in_root)


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a ∘ b for (N, 3) 2-D poses (x, y, yaw): b expressed in a's parent frame."""
    a, b = np.atleast_2d(a), np.atleast_2d(b)
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    return np.column_stack(
        [
            a[:, 0] + c * b[:, 0] - s * b[:, 1],
            a[:, 1] + s * b[:, 0] + c * b[:, 1],
            np.arctan2(np.sin(a[:, 2] + b[:, 2]), np.cos(a[:, 2] + b[:, 2])),
        ]
    )


def invert(a: np.ndarray) -> np.ndarray:
    a = np.atleast_2d(a)
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    return np.column_stack([-c * a[:, 0] - s * a[:, 1], s * a[:, 0] - c * a[:, 1], -a[:, 2]])


@dataclass
class BagData:
    """Everything the metrics need, as arrays; built by `read_bag` (or by hand in tests)."""

    path: str
    topics: Dict[str, str]
    """Topic -> message type, as in the bag."""
    start: float
    end: float
    odom: Series
    """x, y, yaw (in the odometry frame), v (|linear twist|), w, stamp."""
    odom_frame: str
    cmd: Series
    """v, w."""
    scan: Series
    """clearance (m, from the robot centre; inf when no valid return)."""
    collisions: Series
    """x, y (first contact point; NaN when the message has none)."""
    goals: List[GoalMsg]
    results: List[ResultMsg]
    goal_kind: str
    """`action` or `simple`."""
    plans: List[Tuple[float, str, np.ndarray]]
    """(t, frame, (N, 2) points)."""
    tf: TransformTree
    static_map: Optional[GridData] = None
    costmaps: List[GridData] = field(default_factory=list)
    patches: List[GridPatch] = field(default_factory=list)
    notes: List[str] = field(default_factory=list)
    """Warnings found while reading (salvaged bag, missing tf link, ...)."""


# --------------------------------------------------------------------------- reading


def _time(stamp: Any) -> float:
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def _yaw(q: Any) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _grid(msg: Any, t: float) -> GridData:
    info = msg.info
    width, height = int(info.width), int(info.height)
    data = np.asarray(msg.data, dtype=np.int8)
    if data.size != width * height or not (info.resolution > 0):
        raise BagEvalError(
            f"malformed OccupancyGrid at t={t:.3f}: {data.size} cells for {width}x{height}, "
            f"resolution {info.resolution}"
        )
    origin = info.origin.position
    return GridData(
        t,
        _time(msg.header.stamp),
        msg.header.frame_id.lstrip("/"),
        float(info.resolution),
        (float(origin.x), float(origin.y)),
        data.reshape(height, width),
    )


def _scan_points(msg: Any) -> np.ndarray:
    ranges = np.asarray(msg.ranges, dtype=np.float64)
    angles = msg.angle_min + msg.angle_increment * np.arange(len(ranges))
    valid = np.isfinite(ranges) & (ranges >= msg.range_min) & (ranges <= msg.range_max)
    r, a = ranges[valid], angles[valid]
    return np.column_stack([r * np.cos(a), r * np.sin(a)])


_RECORD_MSG, _RECORD_CHUNK, _RECORD_CONN = 0x02, 0x05, 0x07


def _fields(header: bytes) -> Dict[str, bytes]:
    out, pos = {}, 0
    while pos + 4 <= len(header):
        (size,) = struct.unpack_from("<I", header, pos)
        name, _, value = header[pos + 4 : pos + 4 + size].partition(b"=")
        out[name.decode("ascii", "replace")] = value
        pos += 4 + size
    return out


def _records(buf: io.BufferedIOBase) -> Iterator[Tuple[Dict[str, bytes], bytes]]:
    """Records up to the first one that is cut off (a truncated file ends there)."""
    while True:
        head = buf.read(4)
        if len(head) < 4:
            return
        (size,) = struct.unpack("<I", head)
        header = buf.read(size)
        length = buf.read(4)
        if len(header) < size or len(length) < 4:
            return
        (data_size,) = struct.unpack("<I", length)
        data = buf.read(data_size)
        if len(data) < data_size:
            return
        yield _fields(header), data


def _salvage(path: Path) -> Iterator[Tuple[str, str, str, int, bytes]]:
    """(topic, type, msgdef, time ns, raw) from every intact chunk, in file order."""
    connections: Dict[int, Tuple[str, str, str]] = {}
    with path.open("rb") as f:
        if not f.readline().startswith(b"#ROSBAG V2.0"):
            raise BagEvalError(f"{path}: not a ROS 1 bag (file magic is not #ROSBAG V2.0)")
        for header, data in _records(f):
            if header.get("op") != bytes([_RECORD_CHUNK]):
                continue
            compression = header.get("compression", b"none").decode()
            try:
                if compression == "bz2":
                    data = bz2.decompress(data)
                elif compression == "lz4":
                    import lz4.frame

                    data = lz4.frame.decompress(data)
            except Exception:  # a damaged chunk ends the salvage
                return
            for inner, payload in _records(io.BytesIO(data)):
                op = inner.get("op")
                if op == bytes([_RECORD_CONN]):
                    conn = _fields(payload)
                    (cid,) = struct.unpack("<I", inner["conn"])
                    connections[cid] = (
                        inner["topic"].decode(),
                        conn["type"].decode(),
                        conn.get("message_definition", b"").decode(),
                    )
                elif op == bytes([_RECORD_MSG]):
                    (cid,) = struct.unpack("<I", inner["conn"])
                    sec, nsec = struct.unpack("<II", inner["time"])
                    if cid in connections:
                        topic, msgtype, msgdef = connections[cid]
                        yield topic, msgtype, msgdef, sec * 10**9 + nsec, payload


def _ros2_name(msgtype: str) -> str:
    package, _, name = msgtype.partition("/")
    return msgtype if "/msg/" in msgtype else f"{package}/msg/{name}"


def _salvaged_messages(path: Path) -> Tuple[Dict[str, str], List[Tuple[str, float, Any]]]:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    registered: Dict[str, bool] = {}
    topics: Dict[str, str] = {}
    out = []
    for topic, msgtype, msgdef, t_ns, raw in _salvage(path):
        name = _ros2_name(msgtype)
        if name not in registered:
            # A type the store already has is fine.
            with contextlib.suppress(Exception):
                store.register(get_types_from_msg(msgdef, name))
            registered[name] = True
        topics[topic] = name
        try:
            out.append((topic, t_ns * 1e-9, store.deserialize_ros1(raw, name)))
        except Exception:  # the last message may be cut off
            break
    return topics, out


def _read_messages(
    path: Path, wanted: Sequence[str], salvage: bool
) -> Tuple[Dict[str, str], List[Tuple[str, float, Any]], List[str]]:
    from rosbags.highlevel import AnyReader, AnyReaderError

    if not path.is_file():
        raise BagEvalError(f"{path}: no such bag file")
    if path.suffix != ".bag" and _is_ros1(path):
        # e.g. x.bag.active, left by a killed `rosbag record`; AnyReader goes by the suffix.
        why = _unindexed_reason(path)
        return _salvage_or_fail(path, why, wanted, salvage)
    try:
        with AnyReader([path]) as reader:
            topics = {c.topic: c.msgtype for c in reader.connections}
            conns = [c for c in reader.connections if c.topic in wanted]
            messages = [
                (c.topic, t * 1e-9, reader.deserialize(raw, c.msgtype))
                for c, t, raw in reader.messages(connections=conns)
            ]
            return topics, messages, []
    except AnyReaderError as err:
        text = str(err)
        if "not indexed" in text:
            why = "the bag is not indexed (was rosbag record killed?)"
        elif "damaged" in text or "could not be read" in text.lower():
            why = f"the bag is truncated or its index is damaged ({text})"
        else:
            raise BagEvalError(f"{path}: cannot read the bag: {text}") from None
        return _salvage_or_fail(path, why, wanted, salvage)
    except (OSError, ValueError, KeyError, IndexError, struct.error) as err:
        # An intact index over damaged chunk data (bit rot, a bad copy).
        why = f"the bag is corrupt ({type(err).__name__}: {err})"
        return _salvage_or_fail(path, why, wanted, salvage)


def _is_ros1(path: Path) -> bool:
    with path.open("rb") as f:
        return f.read(13) == b"#ROSBAG V2.0\n"


def _unindexed_reason(path: Path) -> str:
    from rosbags.rosbag1 import Reader, ReaderError

    try:
        with Reader(path):
            pass
    except ReaderError as err:
        if "not indexed" in str(err):
            return "the bag is not indexed (was rosbag record killed?)"
        return f"the bag is truncated or its index is damaged ({err})"
    raise BagEvalError(f"{path}: an indexed ROS 1 bag with an odd name: rename it to *.bag")


def _salvage_or_fail(path: Path, why: str, wanted: Sequence[str], salvage: bool):
    if not salvage:
        raise BagEvalError(
            f"{path}: {why}; run `rosbag reindex {path.name}` for a repaired copy, or "
            "pass --salvage to evaluate the intact chunks"
        )
    topics, messages = _salvaged_messages(path)
    if not messages:
        raise BagEvalError(f"{path}: {why}, and no intact message could be salvaged")
    note = (
        f"{why}: evaluated the {len(messages)} messages of the intact chunks "
        f"(up to t={max(m[1] for m in messages):.2f} s)"
    )
    wanted_set = set(wanted)
    return topics, [m for m in messages if m[0] in wanted_set], [note]


def _missing(topic: str, what: str, topics: Mapping[str, str], path: Path) -> BagEvalError:
    listing = "\n  ".join(f"{name} ({kind})" for name, kind in sorted(topics.items()))
    return BagEvalError(
        f"{path}: topic {topic} ({what}) is not in the bag; its topics are:\n  {listing}"
    )


def read_bag(path, topics: TopicConfig = TopicConfig(), salvage: bool = False,
             replay_inputs: bool = False) -> BagData:  # fmt: skip
    """The only stage that touches files: messages of the configured topics -> BagData."""
    path = Path(path)
    names = topics
    goal_topics = [names.goal] if names.goal else ["/move_base/goal", "/move_base_simple/goal"]
    wanted = [
        names.odom, names.cmd_vel, names.scan, names.collision, names.map, names.plan,
        names.tf, names.tf_static, *goal_topics,
    ]  # fmt: skip
    if replay_inputs:
        wanted += [names.costmap, names.updates_topic()]
    # The result topic depends on which goal topic the bag has: read every candidate.
    wanted += [_result_topic(g, names) for g in goal_topics]
    bag_topics, messages, notes = _read_messages(path, wanted, salvage)

    goal_topic = next((g for g in goal_topics if g in bag_topics), None)
    if goal_topic is None:
        raise _missing(" or ".join(goal_topics), "goals", bag_topics, path)
    goal_kind = "action" if bag_topics[goal_topic].endswith("ActionGoal") else "simple"
    result_topic = _result_topic(goal_topic, names)
    if names.pose_from == "odom" and names.odom not in bag_topics:
        raise _missing(names.odom, "odometry; or use --pose-from tf", bag_topics, path)
    if names.pose_from == "tf" and names.tf not in bag_topics:
        raise _missing(names.tf, "tf, for --pose-from tf", bag_topics, path)
    if replay_inputs and names.costmap not in bag_topics:
        raise _missing(names.costmap, "costmap, for --replay", bag_topics, path)

    odom, cmd, collisions, plans = [], [], [], []
    goals: List[GoalMsg] = []
    results: List[ResultMsg] = []
    tf_rows: Dict[str, Tuple[str, List[Tuple[float, float, float, float]]]] = {}
    static_map, costmaps, patches = None, [], []
    odom_frame = ""
    laser_msgs = []
    for topic, t, msg in messages:
        if topic == names.odom:
            pose, twist = msg.pose.pose, msg.twist.twist
            odom_frame = odom_frame or msg.header.frame_id.lstrip("/")
            odom.append(
                (t, pose.position.x, pose.position.y, _yaw(pose.orientation),
                 math.hypot(twist.linear.x, twist.linear.y), twist.angular.z,
                 _time(msg.header.stamp))
            )  # fmt: skip
        elif topic == names.cmd_vel:
            twist = msg.twist if hasattr(msg, "twist") else msg  # TwistStamped too
            cmd.append((t, twist.linear.x, twist.angular.z))
        elif topic == names.scan:
            laser_msgs.append((t, msg.header.frame_id.lstrip("/"), _scan_points(msg)))
        elif topic == names.collision:
            points = list(getattr(msg, "points", []))
            p = (points[0].x, points[0].y) if points else (math.nan, math.nan)
            collisions.append((t, *p))
        elif topic in (names.tf, names.tf_static):
            for tr in msg.transforms:
                child = tr.child_frame_id.lstrip("/")
                parent = tr.header.frame_id.lstrip("/")
                q, p = tr.transform.rotation, tr.transform.translation
                when = -math.inf if topic == names.tf_static else t
                tf_rows.setdefault(child, (parent, []))[1].append((when, p.x, p.y, _yaw(q)))
        elif topic == names.map and static_map is None:
            static_map = _grid(msg, t)
        elif topic == names.plan:
            pts = np.array([[p.pose.position.x, p.pose.position.y] for p in msg.poses])
            plans.append((t, msg.header.frame_id.lstrip("/"), pts.reshape(-1, 2)))
        elif topic == goal_topic:
            if goal_kind == "action":
                target = msg.goal.target_pose
                goal_id = msg.goal_id.id
            else:
                target, goal_id = msg, f"simple-{len(goals)}"
            xy = (float(target.pose.position.x), float(target.pose.position.y))
            goals.append(GoalMsg(t, goal_id, xy, target.header.frame_id.lstrip("/")))
        elif topic == result_topic and goal_kind == "action":
            status = msg.status
            results.append(ResultMsg(t, status.goal_id.id, int(status.status), status.text))
        elif topic == names.costmap:
            costmaps.append(_grid(msg, t))
        elif topic == names.updates_topic():
            data = np.asarray(msg.data, dtype=np.int8).reshape(int(msg.height), int(msg.width))
            patches.append(GridPatch(t, _time(msg.header.stamp), int(msg.x), int(msg.y), data))

    edges = {}
    for child, (parent, rows) in tf_rows.items():
        arr = np.asarray(sorted(rows), dtype=np.float64)
        edges[child] = (parent, arr[:, 0], arr[:, 1:])
    tree = TransformTree(edges)
    scan_rows = []
    for t, frame, points in laser_msgs:
        mount = tree.lookup(names.base_frame, frame, np.array([t]))
        if mount is not None and len(points):
            points = compose(mount, np.column_stack([points, np.zeros(len(points))]))[:, :2]
        clearance = float(np.min(np.hypot(points[:, 0], points[:, 1]))) if len(points) else np.inf
        scan_rows.append((t, clearance))
    times = [m[1] for m in messages]
    return BagData(
        path=str(path),
        topics=bag_topics,
        start=min(times) if times else 0.0,
        end=max(times) if times else 0.0,
        odom=_series(odom, ["x", "y", "yaw", "v", "w", "stamp"]),
        odom_frame=odom_frame or "odom",
        cmd=_series(cmd, ["v", "w"]),
        scan=_series(scan_rows, ["clearance"]),
        collisions=_series(collisions, ["x", "y"]),
        goals=sorted(goals, key=lambda g: g.t),
        results=sorted(results, key=lambda r: r.t),
        goal_kind=goal_kind,
        plans=plans,
        tf=tree,
        static_map=static_map,
        costmaps=costmaps,
        patches=patches,
        notes=notes,
    )


def _result_topic(goal_topic: str, names: TopicConfig) -> str:
    if names.result:
        return names.result
    return goal_topic.rsplit("/", 1)[0] + "/result"


# --------------------------------------------------------------------------- goals and poses


@dataclass
class GoalWindow:
    index: int
    goal_id: str
    goal: Tuple[float, float]
    frame: str
    t_start: float
    t_end: float
    status: Optional[int]
    """Action result status; None without a result (simple goals, bag ended, preempted)."""
    text: str


def goal_windows(data: BagData) -> List[GoalWindow]:
    results = {r.goal_id: r for r in data.results}
    out = []
    for i, goal in enumerate(data.goals):
        next_start = data.goals[i + 1].t if i + 1 < len(data.goals) else data.end
        result = results.get(goal.goal_id)
        if result is not None and result.t <= next_start + 1e-9:
            end, status, text = result.t, result.status, result.text
        elif i + 1 < len(data.goals):
            end, status, text = next_start, None, "preempted by the next goal"
        else:
            end, status, text = data.end, None, "bag ended"
        out.append(GoalWindow(i, goal.goal_id, goal.xy, goal.frame, goal.t, end, status, text))
    return out


def global_frame(data: BagData, names: TopicConfig) -> str:
    if names.global_frame:
        return names.global_frame
    return next((g.frame for g in data.goals if g.frame), "map")


def trajectory(data: BagData, names: TopicConfig) -> Tuple[Series, List[str]]:
    """Robot poses in the global frame: columns x, y, yaw, v, stamp."""
    frame = global_frame(data, names)
    notes = []
    if names.pose_from == "tf":
        child = names.base_frame
        if child not in data.tf.edges:
            raise BagEvalError(f"{data.path}: tf has no transform to {child} (--pose-from tf)")
        times = data.tf.edges[child][1]
        times = times[np.isfinite(times)]
        poses = data.tf.lookup(frame, child, times)
        if poses is None:
            raise BagEvalError(f"{data.path}: tf has no chain {frame} -> {child}")
        speed = np.zeros(len(times))
        if len(times) > 1:
            dt = np.gradient(times)
            step = np.hypot(np.gradient(poses[:, 0]), np.gradient(poses[:, 1]))
            speed = np.divide(step, dt, out=np.zeros_like(step), where=dt > 0)
        cols = {"x": poses[:, 0], "y": poses[:, 1], "yaw": poses[:, 2], "v": speed,
                "stamp": times}  # fmt: skip
        return Series(times, cols), notes
    odom = data.odom
    raw = np.column_stack([odom["x"], odom["y"], odom["yaw"]]) if len(odom) else np.zeros((0, 3))
    link = data.tf.lookup(frame, data.odom_frame, odom.t) if len(odom) else None
    if link is None:
        if len(odom) and frame != data.odom_frame:
            notes.append(f"no tf {frame} -> {data.odom_frame}: odometry taken as {frame}")
        poses = raw
    else:
        poses = compose(link, raw)
    cols = {"x": poses[:, 0], "y": poses[:, 1], "yaw": poses[:, 2], "v": odom["v"],
            "stamp": odom["stamp"]}  # fmt: skip
    return Series(odom.t, cols), notes


# --------------------------------------------------------------------------- metrics


@dataclass
class GoalMetrics:
    index: int
    goal_x: float
    goal_y: float
    outcome: str
    status: str
    time_s: float
    path_length_m: float
    mean_speed: float
    max_speed: float
    mean_abs_dw: float
    jerk_rms: float
    min_clearance_m: float
    safety_stops: int
    collisions: int
    final_distance_m: float
    reference_length_m: float
    barn_score: float
    start_x: float
    start_y: float
    t_start: float
    t_end: float
    collision_points: List[Tuple[float, float]] = field(default_factory=list)


def path_length(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.sum(np.hypot(np.diff(x), np.diff(y)))) if len(x) > 1 else 0.0


def jerk_rms(t: np.ndarray, v: np.ndarray) -> float:
    """RMS of d^2 v / dt^2 (np.gradient, second order); NaN with fewer than 3 samples."""
    if len(t) < 3 or np.any(np.diff(t) <= 0):
        return math.nan
    acc = np.gradient(v, t, edge_order=2)
    jerk = np.gradient(acc, t, edge_order=2)
    return float(np.sqrt(np.mean(jerk**2)))


def barn_score(success: bool, reference_length: float, time_s: float, speed: float = 2.0):
    optimal = reference_length / speed
    if not success or optimal <= 0:
        return 0.0
    return float(optimal / np.clip(time_s, 2 * optimal, 8 * optimal))


def safety_stops(v: np.ndarray, w: np.ndarray) -> int:
    zero = (v == 0.0) & (w == 0.0)
    return int(np.sum(zero[1:] & ~zero[:-1]))


def goal_metrics(
    window: GoalWindow, data: BagData, poses: Series, cfg: EvalConfig = EvalConfig()
) -> GoalMetrics:
    """Metrics of one goal, from arrays only."""
    t0, t1 = window.t_start, window.t_end
    track = poses.window(t0, t1)
    if len(track) == 0:  # nothing in the window: the pose just before it stands still
        before = np.nonzero(poses.t <= t0)[0]
        i = before[-1] if len(before) else 0
        track = Series(poses.t[i : i + 1], {k: v[i : i + 1] for k, v in poses.columns.items()})
    elapsed = t1 - t0
    length = path_length(track["x"], track["y"]) if len(track) else 0.0
    start = (float(track["x"][0]), float(track["y"][0])) if len(track) else (math.nan,) * 2
    end = (float(track["x"][-1]), float(track["y"][-1])) if len(track) else (math.nan,) * 2
    final_distance = math.hypot(end[0] - window.goal[0], end[1] - window.goal[1])

    cmd = data.cmd.window(t0, t1)
    active = cmd.t < t1 - _END_MARGIN
    stops = safety_stops(cmd["v"][active], cmd["w"][active]) if np.any(active) else 0
    mean_dw = float(np.mean(np.abs(np.diff(cmd["w"])))) if len(cmd) > 1 else math.nan

    stamps = track["stamp"]
    times = stamps if len(stamps) > 2 and np.all(np.diff(stamps) > 0) else track.t
    scan = data.scan.window(t0, t1)
    clearance = float(np.min(scan["clearance"])) if len(scan) else math.nan
    hits = data.collisions.window(t0, t1)
    points = [(float(x), float(y)) for x, y in zip(hits["x"], hits["y"]) if np.isfinite(x)]
    too_close = scan["clearance"] < cfg.collision_distance
    if np.any(too_close) and len(poses):
        t_hit = scan.t[np.argmax(too_close)]
        i = int(np.clip(np.searchsorted(poses.t, t_hit), 0, len(poses) - 1))
        points.append((float(poses["x"][i]), float(poses["y"][i])))

    plan = next((p for t, f, p in data.plans if t0 <= t <= t1 and len(p) > 1), None)
    reference = (
        path_length(plan[:, 0], plan[:, 1])
        if plan is not None
        else math.hypot(window.goal[0] - start[0], window.goal[1] - start[1])
    )
    reached = (
        window.status == SUCCEEDED
        if window.status is not None
        else final_distance <= cfg.goal_tolerance
    )
    if len(hits) or np.any(too_close):
        outcome = "collision"
    elif elapsed > cfg.time_limit:
        outcome = "timeout"
    elif reached:
        outcome = "success"
    else:
        outcome = "aborted"
    status = STATUS_NAMES.get(window.status, "no result") if window.status is not None else ""
    return GoalMetrics(
        index=window.index,
        goal_x=window.goal[0],
        goal_y=window.goal[1],
        outcome=outcome,
        status=(f"{status}: {window.text}" if status else window.text).strip(": "),
        time_s=elapsed,
        path_length_m=length,
        mean_speed=length / elapsed if elapsed > 0 else math.nan,
        max_speed=float(np.max(np.abs(track["v"]))) if len(track) else math.nan,
        mean_abs_dw=mean_dw,
        jerk_rms=jerk_rms(times, track["v"]),
        min_clearance_m=clearance,
        safety_stops=stops,
        collisions=len(hits) + int(np.any(too_close) and not len(hits)),
        final_distance_m=final_distance,
        reference_length_m=reference,
        barn_score=barn_score(outcome == "success", reference, elapsed, cfg.reference_speed),
        start_x=start[0],
        start_y=start[1],
        t_start=t0,
        t_end=t1,
        collision_points=points,
    )


def _nanmean(values: Sequence[float]) -> float:
    arr = np.asarray([v for v in values if v is not None], dtype=np.float64)
    arr = arr[np.isfinite(arr)]
    return float(np.mean(arr)) if len(arr) else math.nan


def summarize(goals: Sequence[GoalMetrics]) -> Dict[str, float]:
    n = len(goals)

    def rate(outcome: str) -> float:
        return sum(g.outcome == outcome for g in goals) / n if n else math.nan

    clearances = [g.min_clearance_m for g in goals if np.isfinite(g.min_clearance_m)]
    return {
        "goals": n,
        "success_rate": rate("success"),
        "collision_rate": rate("collision"),
        "timeout_rate": rate("timeout"),
        "aborted_rate": rate("aborted"),
        "mean_time_s": _nanmean([g.time_s for g in goals]),
        "mean_success_time_s": _nanmean([g.time_s for g in goals if g.outcome == "success"]),
        "total_path_m": float(sum(g.path_length_m for g in goals)),
        "mean_speed": _nanmean([g.mean_speed for g in goals]),
        "max_speed": max((g.max_speed for g in goals), default=math.nan),
        "mean_abs_dw": _nanmean([g.mean_abs_dw for g in goals]),
        "jerk_rms": _nanmean([g.jerk_rms for g in goals]),
        "min_clearance_m": min(clearances) if clearances else math.nan,
        "safety_stops": int(sum(g.safety_stops for g in goals)),
        "collisions": int(sum(g.collisions for g in goals)),
        "barn_score": _nanmean([g.barn_score for g in goals]),
    }


def evaluate(data: BagData, names: TopicConfig, cfg: EvalConfig) -> Dict[str, Any]:
    poses, notes = trajectory(data, names)
    goals = [goal_metrics(w, data, poses, cfg) for w in goal_windows(data)]
    return {
        "bag": data.path,
        "frame": global_frame(data, names),
        "notes": data.notes + notes,
        "summary": summarize(goals),
        "goals": goals,
        "trajectory": np.column_stack([poses["x"], poses["y"]]),
    }


# --------------------------------------------------------------------------- replay


def _patch(grid: np.ndarray, patch: GridPatch) -> None:
    h, w = patch.data.shape
    if patch.y + h <= grid.shape[0] and patch.x + w <= grid.shape[1]:
        grid[patch.y : patch.y + h, patch.x : patch.x + w] = patch.data


def replay(core, data: BagData, names: TopicConfig, safety_period: float = 0.2):
    """Our planner's decision at every recorded cmd_vel inside a goal: list of row dicts.

    Inputs at a command's record time t: the newest costmap (full grid with the updates
    after it applied), the newest odometry (velocity and, in the costmap frame, the pose),
    the newest global plan of the goal (else a straight line to the goal), in the costmap
    frame through the bag's tf. `now` is t, so the staleness guard judges record times.
    """
    from drl_local_planner.planner import straight_path, transform_path

    if not data.costmaps:
        raise BagEvalError(f"{data.path}: no costmap message to replay")
    frame = global_frame(data, names)
    events = sorted(
        [(g.t, 0, g) for g in data.costmaps] + [(p.t, 1, p) for p in data.patches],
        key=lambda e: (e[0], e[1]),
    )
    rows = []
    grid, stamp, cells, next_event = None, None, None, 0
    for window in goal_windows(data):
        core.reset()
        cmd = data.cmd.window(window.t_start, window.t_end - 1e-9)
        for t, rec_v, rec_w in zip(cmd.t, cmd["v"], cmd["w"]):
            while next_event < len(events) and events[next_event][0] <= t:
                _, kind, item = events[next_event]
                next_event += 1
                if kind == 0:
                    grid, stamp, cells = item, item.stamp, item.data.copy()
                elif grid is not None:
                    _patch(cells, item)
                    stamp = item.stamp
            i = int(np.searchsorted(data.odom.t, t, side="right")) - 1
            row = {"t": t, "goal": window.index, "rec_v": rec_v, "rec_w": rec_w}
            if grid is None or i < 0:
                decision = core.stop(["no costmap or odometry yet"])
            else:
                odom_pose = np.array([[data.odom[k][i] for k in ("x", "y", "yaw")]])
                link = data.tf.lookup(grid.frame, data.odom_frame, np.array([t]))
                pose = compose(link, odom_pose)[0] if link is not None else odom_pose[0]
                plans = [p for pt, _, p in data.plans if window.t_start <= pt <= t]
                plan_frame = next(
                    (f for pt, f, _ in reversed(data.plans) if window.t_start <= pt <= t), frame
                )
                path = plans[-1] if plans else straight_path(pose[:2], window.goal)
                if plans or frame != grid.frame:
                    source = plan_frame if plans else frame
                    to_grid = data.tf.lookup(grid.frame, source, np.array([t]))
                    if to_grid is not None and not plans:
                        path = straight_path(
                            pose[:2], transform_path(np.array([window.goal]), to_grid[0])[0]
                        )
                    elif to_grid is not None:
                        path = transform_path(path, to_grid[0])
                decision = core.decide(
                    cells,
                    grid.resolution,
                    grid.origin,
                    tuple(pose),
                    path,
                    (data.odom["v"][i], data.odom["w"][i]),
                    t,
                    {"costmap": stamp, "odom": data.odom["stamp"][i]},
                )
            policy = decision.policy_command or (math.nan, math.nan)
            row.update(
                our_v=decision.command[0],
                our_w=decision.command[1],
                policy_v=policy[0],
                policy_w=policy[1],
                action=-1 if decision.action is None else decision.action,
                safety_stop=bool(decision.reasons),
                reasons="; ".join(decision.reasons),
            )
            rows.append(row)
    return rows


def replay_summary(rows: Sequence[Mapping[str, Any]]) -> Dict[str, float]:
    if not rows:
        return {"steps": 0}
    rec_v = np.array([r["rec_v"] for r in rows])
    rec_w = np.array([r["rec_w"] for r in rows])
    our_v = np.array([r["our_v"] for r in rows])
    our_w = np.array([r["our_w"] for r in rows])
    rec_go = (rec_v != 0) | (rec_w != 0)
    our_go = (our_v != 0) | (our_w != 0)
    return {
        "steps": len(rows),
        "mean_abs_dv": float(np.mean(np.abs(our_v - rec_v))),
        "mean_abs_dw": float(np.mean(np.abs(our_w - rec_w))),
        "stop_go_agreement": float(np.mean(rec_go == our_go)),
        "safety_stop_rate": float(np.mean([r["safety_stop"] for r in rows])),
    }


def make_core(model: str, robot_radius: float, control_period: float):
    from drl_local_planner.planner import LocalPlannerCore
    from drl_local_planner.qnetwork import QPolicy
    from drl_local_planner.safety import SafetyConfig

    try:
        policy, obs_cfg, actions, _ = QPolicy.from_checkpoint(model, backend="numpy")
    except (OSError, ValueError) as err:
        raise BagEvalError(f"--replay {model}: cannot load the model: {err}") from None
    safety = SafetyConfig(
        timeouts={"costmap": 0.5, "odom": 0.5},
        control_period=control_period,
        footprint_radius=robot_radius,
    )
    return LocalPlannerCore.from_parts(policy, obs_cfg, actions, safety)


# --------------------------------------------------------------------------- output

_ROWS = [
    ("goals", "goals", "{:.0f}"),
    ("success_rate", "success rate", "{:.2f}"),
    ("collision_rate", "collision rate", "{:.2f}"),
    ("timeout_rate", "timeout rate", "{:.2f}"),
    ("aborted_rate", "aborted rate", "{:.2f}"),
    ("mean_time_s", "mean time (s)", "{:.2f}"),
    ("mean_success_time_s", "mean time, successes (s)", "{:.2f}"),
    ("total_path_m", "path length, total (m)", "{:.2f}"),
    ("mean_speed", "mean speed (m/s)", "{:.3f}"),
    ("max_speed", "max speed (m/s)", "{:.3f}"),
    ("mean_abs_dw", "mean |dw| per step (rad/s)", "{:.3f}"),
    ("jerk_rms", "jerk RMS (m/s^3)", "{:.2f}"),
    ("min_clearance_m", "min clearance (m)", "{:.3f}"),
    ("safety_stops", "safety stops", "{:.0f}"),
    ("collisions", "collisions", "{:.0f}"),
    ("barn_score", "BARN score", "{:.3f}"),
]
_REPLAY_ROWS = [
    ("steps", "replay steps", "{:.0f}"),
    ("mean_abs_dv", "replay mean |dv| (m/s)", "{:.3f}"),
    ("mean_abs_dw", "replay mean |dw| (rad/s)", "{:.3f}"),
    ("stop_go_agreement", "replay stop/go agreement", "{:.2f}"),
    ("safety_stop_rate", "replay safety-stop rate", "{:.2f}"),
]


def _fmt(template: str, value: Any) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return template.format(value)


def format_table(results: Mapping[str, Mapping[str, Any]]) -> str:
    """One row per metric, one column per bag (label -> evaluate() result)."""
    labels = list(results)
    rows = [["metric", *labels]]
    for key, name, template in _ROWS:
        rows.append([name, *(_fmt(template, results[b]["summary"].get(key)) for b in labels)])
    if any("replay" in r for r in results.values()):
        for key, name, template in _REPLAY_ROWS:
            rows.append(
                [name, *(_fmt(template, results[b].get("replay", {}).get(key)) for b in labels)]
            )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = [
        "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
        for r in rows
    ]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


def _goal_rows(results: Mapping[str, Mapping[str, Any]]) -> List[Dict[str, Any]]:
    rows = []
    for label, result in results.items():
        for goal in result["goals"]:
            row = {"bag": label, **asdict(goal)}
            row["collision_points"] = " ".join(f"{x:.3f},{y:.3f}" for x, y in goal.collision_points)
            rows.append(row)
    return rows


def write_csv(path, rows: Sequence[Mapping[str, Any]]) -> None:
    if not rows:
        Path(path).write_text("")
        return
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def _jsonable(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    return value


def write_json(path, results: Mapping[str, Mapping[str, Any]]) -> None:
    out = {
        "bags": [
            {
                "label": label,
                "bag": r["bag"],
                "frame": r["frame"],
                "notes": r["notes"],
                "summary": r["summary"],
                "replay": r.get("replay"),
                "goals": [asdict(g) for g in r["goals"]],
            }
            for label, r in results.items()
        ]
    }
    Path(path).write_text(json.dumps(_jsonable(out), indent=2) + "\n")


def plot_png(path, results: Mapping[str, Mapping[str, Any]], static_map=None) -> None:
    """Trajectories over the static map; start o, goal *, collision x; a colour per bag."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 7))
    if static_map is not None:
        h, w = static_map.data.shape
        ox, oy = static_map.origin
        res = static_map.resolution
        shade = np.where(static_map.data < 0, 0.5, 1.0 - static_map.data / 100.0)
        ax.imshow(shade, cmap="gray", vmin=0, vmax=1, origin="lower",
                  extent=(ox, ox + w * res, oy, oy + h * res))  # fmt: skip
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, (label, result) in enumerate(results.items()):
        colour = colours[k % len(colours)]
        traj = result["trajectory"]
        if len(traj):
            ax.plot(traj[:, 0], traj[:, 1], "-", color=colour, lw=1.5, label=label)
        for g in result["goals"]:
            ax.plot(g.start_x, g.start_y, "o", color=colour, ms=6, mfc="none")
            ax.plot(g.goal_x, g.goal_y, "*", color=colour, ms=12,
                    mec="black" if g.outcome == "success" else colour)  # fmt: skip
            ax.annotate(f"{g.index}:{g.outcome}", (g.goal_x, g.goal_y), fontsize=7,
                        xytext=(4, 4), textcoords="offset points")  # fmt: skip
            for x, y in g.collision_points:
                ax.plot(x, y, "x", color="red", ms=9, mew=2)
    frames = {r["frame"] for r in results.values()}
    ax.set_xlabel(f"x ({'/'.join(sorted(frames))}) [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    ax.set_title("trajectories (o start, * goal, x collision)")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------- CLI


def _labels(paths: Sequence[str]) -> List[str]:
    names = [Path(p).name for p in paths]
    if len(set(names)) == len(names):
        return names
    return [str(Path(p).parent.name + "/" + Path(p).name) for p in paths]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m training.bag_eval",
        description="Per-goal navigation metrics from ROS 1 bags (one column per bag).",
    )
    p.add_argument("bags", nargs="+", metavar="BAG")
    d = TopicConfig()
    p.add_argument("--odom", default=d.odom)
    p.add_argument("--cmd-vel", default=d.cmd_vel)
    p.add_argument("--goal-topic", default=d.goal,
                   help="move_base action goal or PoseStamped topic "
                        "(default: /move_base/goal, else /move_base_simple/goal)")  # fmt: skip
    p.add_argument("--result-topic", default=d.result, help="default: <goal ns>/result")
    p.add_argument("--scan", default=d.scan)
    p.add_argument("--costmap", default=d.costmap)
    p.add_argument("--costmap-updates", default=d.costmap_updates)
    p.add_argument("--collision", default=d.collision)
    p.add_argument("--map", default=d.map)
    p.add_argument("--plan", default=d.plan)
    p.add_argument("--pose-from", choices=("odom", "tf"), default=d.pose_from)
    p.add_argument("--base-frame", default=d.base_frame)
    p.add_argument("--global-frame", default=d.global_frame)
    e = EvalConfig()
    p.add_argument("--goal-tolerance", type=float, default=e.goal_tolerance)
    p.add_argument("--collision-distance", type=float, default=e.collision_distance)
    p.add_argument("--time-limit", type=float, default=e.time_limit)
    p.add_argument("--salvage", action="store_true",
                   help="read the intact chunks of a truncated or unindexed bag")  # fmt: skip
    p.add_argument("--csv", help="per-goal rows")
    p.add_argument("--json")
    p.add_argument("--png")
    p.add_argument("--replay", metavar="MODEL", help="replay the bag through LocalPlannerCore")
    p.add_argument("--replay-csv", help="per-step replay rows")
    p.add_argument("--control-period", type=float, default=0.2, help="replay's safety period")
    return p


def run(args: argparse.Namespace, out=None) -> Dict[str, Dict[str, Any]]:
    names = TopicConfig(
        odom=args.odom,
        cmd_vel=args.cmd_vel,
        goal=args.goal_topic,
        result=args.result_topic,
        scan=args.scan,
        costmap=args.costmap,
        costmap_updates=args.costmap_updates,
        collision=args.collision,
        map=args.map,
        plan=args.plan,
        pose_from=args.pose_from,
        base_frame=args.base_frame,
        global_frame=args.global_frame,
    )
    cfg = EvalConfig(args.goal_tolerance, args.collision_distance, args.time_limit)
    core = (
        make_core(args.replay, args.collision_distance, args.control_period)
        if args.replay
        else None
    )
    results, maps, steps = {}, [], []
    for label, bag in zip(_labels(args.bags), args.bags):
        data = read_bag(bag, names, salvage=args.salvage, replay_inputs=core is not None)
        result = evaluate(data, names, cfg)
        if core is not None:
            rows = replay(core, data, names)
            result["replay"] = replay_summary(rows)
            steps += [{"bag": label, **r} for r in rows]
        results[label] = result
        maps.append(data.static_map)
        for note in result["notes"]:
            print(f"note: {label}: {note}", file=sys.stderr)
    print(format_table(results), file=out or sys.stdout)
    if args.csv:
        write_csv(args.csv, _goal_rows(results))
    if args.json:
        write_json(args.json, results)
    if args.png:
        plot_png(args.png, results, next((m for m in maps if m is not None), None))
    if args.replay_csv:
        write_csv(args.replay_csv, steps)
    return results


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        run(args)
    except BagEvalError as err:
        print(f"bag_eval: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
