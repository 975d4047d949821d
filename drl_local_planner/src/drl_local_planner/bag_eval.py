"""Evaluate navigation runs from ROS 1 bags of any robot: goals or plain drives (teleop).

    rosrun drl_local_planner bag_eval BAG [BAG ...] [--report DIR] [--csv F] [--json F] [--png F]
    python -m drl_local_planner.bag_eval robot.bag --list           # topics, types, rates, flags
    python -m drl_local_planner.bag_eval run.bag --replay MODEL.pt --replay-csv steps.csv

A pipeline of pure functions; ``read_bag`` is the only stage that opens files:

    read_bag -> BagData (messages as arrays, record times and header stamps side by side)
    timebase -> clock offsets, bursts; every stream on one time axis
    trajectory -> poses in odom (continuous, for distances) and in the global frame (shown)
    windows -> goals (move_base) or segments (whole bag, --segments windows, cut at stops)
    window_metrics -> one WindowMetrics per goal or segment; summarize -> one column per bag
    report: table, CSV, JSON, markdown summary, one multi-panel PNG per goal or segment

Definitions (the README's bag-evaluation section repeats them for users):

* time axis: the bag's record time. A stream with header stamps (odometry, scan, tf, costmap,
  TwistStamped) is placed on it by its stamps minus the stream's clock offset, the median of
  stamp - record time, when that offset is larger than ``--clock-tolerance`` (a robot whose
  clock is not the recorder's); smaller offsets are transport latency and are kept. Every
  derivative (speed from tf, acceleration, jerk) uses header stamps, never record times.
* burst: 3 or more messages of one stream recorded closer together than a quarter of the
  stream's period (e.g. odometry queued over WiFi). Derivatives by record time across a
  burst are meaningless; the report says which streams have bursts and which metrics would
  have needed record times.
* window: a goal (from its message to its action result matched by goal id, else to the
  next goal, else to the bag end; both ends at the messages' header stamps, placed on the
  axis like any stream, record times only where a message has no stamp) or a segment
  (``--segments``: ``whole``, ``START:END,...`` in seconds from the bag start, or
  ``stops:N`` = the moving parts between rests longer than N s). Without goals the whole
  bag is one segment.
* distance (path length): travelled in the odometry frame, which is continuous; positions
  are shown in the global frame (``--global-frame``, default: the goals' frame, else map
  when tf links it, else odom). A localisation correction (the change of the global ->
  odom transform between two poses, measured at the robot) is not distance: corrections
  larger than ``--jump-threshold`` are reported as jumps, all of them as a total.
* goal: transformed into the global frame with the bag's tf at the goal's time.
* outcome (goals; run_metrics): collision, timeout (longer than ``--time-limit``), success
  (action result SUCCEEDED, else final distance <= ``--goal-tolerance``), unfinished (the
  bag ends before the goal's result, e.g. a salvaged bag: no outcome known, so it is left
  out of the rates, mean times and BARN score), aborted.
* collision: a collision message (simulator), or a scan clearance below
  ``--collision-distance`` (default: ``--footprint-radius``) that the robot drove into: it
  moved at least 0.025 m (0.05 m/s) in the 0.5 s before, and the closest return lies ahead
  of that motion (within 80 degrees of it). Any other close return is a "contact",
  reported but not a collision: the robot standing still (someone picking it up, a person
  stepping close to a parked robot), or the return beside or behind its motion (a hand
  reaching for it mid-run). Events closer than 1 s apart are one event.
* near-miss: clearance below ``--footprint-radius`` + ``--near-miss-margin`` without a
  collision; consecutive scans in the zone are one event, at their smallest clearance.
* clearance: distance from the robot centre (base frame origin) to the nearest valid scan
  return (finite, inside [range_min, range_max]); the laser's mounting pose from tf when
  the bag has it.
* rest: odometry speed below 0.02 m/s and |w| below 0.05 rad/s. A stop: a rest of at least
  0.5 s after motion. Time at rest: the summed rest time of the window.
* safety stops (goals only): a zero command after a non-zero one, with a non-zero command
  after it in the same goal, i.e. the planner stopped and then went on. The zero that
  move_base sends on success or abort is not one (nothing of the goal follows it; the
  goal's last 0.1 s is left out, so the next goal's first command does not count). Without
  a goal the commands are an operator's: a zero there is letting go of the stick, so the
  metric is n/a and "stops" (from odometry) stand in. ``--replay`` counts the safety
  layer's own stops.
* |dw| per second: the summed |change of cmd_vel's angular.z| over the window's commands
  divided by the time they span [rad/s^2]; unlike a per-step mean it does not depend on
  the publishing rate.
* jerk: RMS of d^2 v/dt^2 of the odometry speed, on header stamps.
* max speed: the largest |twist| of the odometry (with ``--pose-from tf``: the pose's
  finite differences on the transforms' stamps). Mean speed: distance / duration.
* BARN score (goals): success * OT / clip(AT, 2 OT, 8 OT), OT = reference length /
  ``--max-speed`` (default: the robot's top speed measured in the bag, which the notes
  say), reference = the first global plan in the window, else the straight line.
* A metric whose input is missing is n/a with the reason (never 0); a configured topic of
  the wrong type is an error naming the type found and the type expected; a topic named
  on the command line that is not in the bag is an error listing the bag's topics.
"""

from __future__ import annotations

import argparse
import bz2
import contextlib
import csv
import io
import json
import math
import re
import struct
import sys
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from box2d_sim import pose2d
from drl_local_planner.run_metrics import (
    GOAL_STATUS_NAMES,
    goal_outcome,
    goal_success,
    path_length,
    summarize_goals,
)

__all__ = [
    "BagData",
    "BagEvalError",
    "EvalConfig",
    "TimeBase",
    "TopicConfig",
    "Trajectory",
    "TransformTree",
    "Window",
    "WindowMetrics",
    "barn_score",
    "clock_offset",
    "compose",
    "detect_bursts",
    "evaluate",
    "format_table",
    "invert",
    "jerk_rms",
    "list_topics",
    "main",
    "make_core",
    "path_length",
    "plot_png",
    "plot_window_png",
    "read_bag",
    "replay",
    "replay_summary",
    "safety_stops",
    "summarize",
    "summarize_goals",
    "timebase",
    "trajectory",
    "window_metrics",
    "windows",
    "write_csv",
    "write_json",
    "write_markdown",
    "write_report",
]

SUCCEEDED = 3
REST_SPEED = 0.02
"""m/s below which (with |w| < REST_TURN) the robot is at rest."""
REST_TURN = 0.05
MIN_STOP_S = 0.5
"""A rest shorter than this is not a stop (a reversal, a pause of the controller)."""
DRIVING_SPEED = 0.05
"""m/s (mean over DRIVING_LOOKBACK_S) the robot must drive towards a close return for a hit."""
DRIVING_LOOKBACK_S = 0.5
AHEAD_DEG = 80.0
"""A close return within this angle of the robot's motion is one it drove into."""
EVENT_GAP_S = 1.0
END_MARGIN_S = 0.1
"""Seconds before a goal's end where a zero command is move_base's sign-off, not a stop."""
"""Contacts closer together than this are one event."""


class BagEvalError(Exception):
    """A bag that cannot be evaluated as asked; the message says why and what to do."""


# --------------------------------------------------------------------------- configuration

# Accepted message types per role (ROS 2 spelling, as rosbags names them).
EXPECTED_TYPES = {
    "odom": ("nav_msgs/msg/Odometry",),
    "cmd_vel": ("geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped"),
    "scan": ("sensor_msgs/msg/LaserScan",),
    "goal": ("move_base_msgs/msg/MoveBaseActionGoal", "geometry_msgs/msg/PoseStamped"),
    "result": ("move_base_msgs/msg/MoveBaseActionResult",),
    "costmap": ("nav_msgs/msg/OccupancyGrid",),
    "costmap_updates": ("map_msgs/msg/OccupancyGridUpdate",),
    "collision": ("box2d_sim/msg/Collision",),
    "map": ("nav_msgs/msg/OccupancyGrid",),
    "plan": ("nav_msgs/msg/Path",),
    "tf": ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage"),
    "tf_static": ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage"),
}
FLAGS = {
    "odom": "--odom",
    "cmd_vel": "--cmd-vel",
    "scan": "--scan",
    "goal": "--goal-topic",
    "result": "--result-topic",
    "costmap": "--costmap",
    "costmap_updates": "--costmap-updates",
    "collision": "--collision",
    "map": "--map",
    "plan": "--plan",
    "tf": "--tf",
    "tf_static": "--tf-static",
}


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
    """`odom` (odometry, moved into the global frame with tf when the bag has the link) or `tf`."""
    base_frame: str = "base_link"
    global_frame: str = ""
    """Frame of positions and goals; empty = the goals' frame, else map if tf has it, else odom."""
    explicit: Tuple[str, ...] = ()
    """Roles the user named on the command line: absent from the bag is an error, not n/a."""

    def updates_topic(self) -> str:
        return self.costmap_updates or self.costmap + "_updates"

    def topic(self, role: str) -> str:
        return self.updates_topic() if role == "costmap_updates" else getattr(self, role)


@dataclass(frozen=True)
class EvalConfig:
    goal_tolerance: float = 0.3
    """Metres from the goal that count as reached when the bag has no action result."""
    footprint_radius: float = 0.2
    """The robot's radius: near-miss zone base, replay's stop-zone footprint."""
    collision_distance: Optional[float] = None
    """A clearance below this while driving is a collision; None = footprint_radius."""
    near_miss_margin: float = 0.1
    """Clearance below footprint_radius + this (and no collision) is a near-miss."""
    time_limit: float = 100.0
    """Seconds after which a goal counts as a timeout (BARN: 100 s)."""
    max_speed: Optional[float] = None
    """m/s of BARN's optimal time OT; None = the robot's top speed measured in the bag."""
    clock_tolerance: float = 0.5
    """|stamp - record time| (median) above which a stream's clock offset is corrected."""
    clock_offset: Optional[float] = None
    """Force one offset (s, stamp - record time) for every stamped stream; None = detect."""
    jump_threshold: float = 0.1
    """Metres of localisation correction between two poses reported as a jump."""
    segments: str = "auto"
    """`auto` (goals, else the whole bag), `whole`, `START:END,...` or `stops:N`."""

    def hit_distance(self) -> float:
        return self.footprint_radius if self.collision_distance is None else self.collision_distance


# --------------------------------------------------------------------------- data


@dataclass
class Series:
    """Time-stamped rows: ``t`` (s) and named columns of the same length."""

    t: np.ndarray
    columns: Dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.t)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def window(self, t0: float, t1: float) -> Series:
        keep = (self.t >= t0) & (self.t <= t1)
        return self.take(keep)

    def take(self, keep: np.ndarray) -> Series:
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
    stamp: float = math.nan
    """Header stamp (an action goal without one: its goal id's); NaN for none."""


@dataclass
class ResultMsg:
    t: float
    goal_id: str
    status: int
    text: str
    stamp: float = math.nan


@dataclass
class ScanMsg:
    t: float
    """Record time."""
    stamp: float
    frame: str
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: np.ndarray
    """float32."""

    def points(self) -> np.ndarray:
        """(N, 2) valid returns in the laser frame (REP 117: only finite, in range)."""
        r = self.ranges.astype(np.float64)
        a = self.angle_min + self.angle_increment * np.arange(len(r))
        valid = np.isfinite(r) & (r >= self.range_min) & (r <= self.range_max)
        return np.column_stack([r[valid] * np.cos(a[valid]), r[valid] * np.sin(a[valid])])


@dataclass
class TfRow:
    t: float
    """Record time (-inf for /tf_static)."""
    stamp: float
    parent: str
    child: str
    x: float
    y: float
    yaw: float


class TransformTree:
    """2-D tf tree: latest transform at or before a time (the first one before its first).

    ``edges[child] = (parent, t, values)``: t sorted, values (N, 3) x, y, yaw; static
    transforms have a single row at t = -inf.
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

    def parent(self, frame: str) -> Optional[str]:
        edge = self.edges.get(frame)
        return edge[0] if edge else None


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a * b for (N, 3) 2-D poses (x, y, yaw): b expressed in a's parent frame."""
    return pose2d.compose(np.atleast_2d(a), np.atleast_2d(b))


def invert(a: np.ndarray) -> np.ndarray:
    """Row-wise inverse of (N, 3) 2-D poses."""
    return pose2d.invert(np.atleast_2d(a))


@dataclass
class BagData:
    """Everything the metrics need, as arrays; built by `read_bag` (or by hand in tests).

    Times are record times; `stamp` columns are the header stamps (NaN where the message
    has none). Nothing is aligned here: `timebase` does that.
    """

    path: str
    topics: Dict[str, List[str]]
    """Topic -> message types (more than one when e.g. tf and tf2 share /tf)."""
    counts: Dict[str, int]
    start: float
    end: float
    odom: Series
    """x, y, yaw (in the odometry frame), v (|linear twist|), w, stamp."""
    odom_frame: str
    cmd: Series
    """v, w, stamp (NaN for Twist)."""
    scans: List[ScanMsg]
    collisions: Series
    """x, y (first contact point; NaN when the message has none)."""
    goals: List[GoalMsg]
    results: List[ResultMsg]
    goal_kind: str
    """`action`, `simple`, or `` (no goal topic in the bag)."""
    goal_topic: str
    plans: List[Tuple[float, str, np.ndarray]]
    """(t, frame, (N, 2) points)."""
    tf_rows: List[TfRow]
    static_map: Optional[GridData] = None
    costmaps: List[GridData] = field(default_factory=list)
    patches: List[GridPatch] = field(default_factory=list)
    notes: List[str] = field(default_factory=list)
    """Warnings found while reading (salvaged bag, topics not in the bag, ...)."""
    missing: Dict[str, str] = field(default_factory=dict)
    """Role -> why it has no data (topic not in the bag, no messages)."""


# --------------------------------------------------------------------------- reading


def _time(stamp: Any) -> float:
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def _stamp(header: Any) -> float:
    """Header stamp in s; NaN for a zero stamp (a driver that does not stamp)."""
    value = _time(header.stamp)
    return value if value > 0 else math.nan


def _yaw(q: Any) -> float:
    return pose2d.yaw_from_quaternion(q)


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
        _stamp(msg.header),
        msg.header.frame_id.lstrip("/"),
        float(info.resolution),
        (float(origin.x), float(origin.y)),
        data.reshape(height, width),
    )


def _ros1_name(msgtype: str) -> str:
    return msgtype.replace("/msg/", "/")


_RECORD_MSG, _RECORD_CHUNK, _RECORD_CONN = 0x02, 0x05, 0x07


def _fields(header: bytes) -> Dict[str, bytes]:
    out, pos = {}, 0
    while pos + 4 <= len(header):
        (size,) = struct.unpack_from("<I", header, pos)
        name, _, value = header[pos + 4 : pos + 4 + size].partition(b"=")
        out[name.decode("ascii", "replace")] = value  # novermin (bytes, not str)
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
            compression = header.get("compression", b"none").decode()  # novermin (bytes, not str)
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
                        inner["topic"].decode(),  # novermin (bytes, not str)
                        conn["type"].decode(),  # novermin (bytes, not str)
                        conn.get("message_definition", b"").decode(),  # novermin (bytes, not str)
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


Message = Tuple[str, float, Any]
"""(topic, record time s, deserialised message)."""


@dataclass
class RawBag:
    """What the file holds: topic -> types, topic -> (record times), the wanted messages."""

    topics: Dict[str, List[str]]
    times: Dict[str, np.ndarray]
    messages: List[Message]
    notes: List[str]


def _salvaged_messages(path: Path) -> RawBag:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    registered: Dict[str, bool] = {}
    topics: Dict[str, List[str]] = {}
    times: Dict[str, List[float]] = {}
    out = []
    for topic, msgtype, msgdef, t_ns, raw in _salvage(path):
        name = _ros2_name(msgtype)
        if name not in registered:
            # A type the store already has is fine.
            with contextlib.suppress(Exception):
                store.register(get_types_from_msg(msgdef, name))
            registered[name] = True
        kinds = topics.setdefault(topic, [])
        if name not in kinds:
            kinds.append(name)
        try:
            out.append((topic, t_ns * 1e-9, store.deserialize_ros1(raw, name)))
        except Exception:  # the last message may be cut off
            break
        times.setdefault(topic, []).append(t_ns * 1e-9)
    return RawBag(topics, {k: np.asarray(v) for k, v in times.items()}, out, [])


def _read_messages(path: Path, wanted: Sequence[str], salvage: bool) -> RawBag:
    from rosbags.highlevel import AnyReader, AnyReaderError

    if not path.is_file():
        raise BagEvalError(f"{path}: no such bag file")
    if path.suffix != ".bag" and _is_ros1(path):
        # e.g. x.bag.active, left by a killed `rosbag record`; AnyReader goes by the suffix.
        why = _unindexed_reason(path)
        return _salvage_or_fail(path, why, wanted, salvage)
    try:
        with AnyReader([path]) as reader:
            topics: Dict[str, List[str]] = {}
            for c in reader.connections:
                kinds = topics.setdefault(c.topic, [])
                if c.msgtype not in kinds:
                    kinds.append(c.msgtype)
            wanted_set = set(wanted)
            times: Dict[str, List[float]] = {}
            messages = []
            for c, t, raw in reader.messages():
                times.setdefault(c.topic, []).append(t * 1e-9)
                if c.topic in wanted_set:
                    messages.append((c.topic, t * 1e-9, reader.deserialize(raw, c.msgtype)))
            return RawBag(topics, {k: np.asarray(v) for k, v in times.items()}, messages, [])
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


def _salvage_or_fail(path: Path, why: str, wanted: Sequence[str], salvage: bool) -> RawBag:
    if not salvage:
        raise BagEvalError(
            f"{path}: {why}; run `rosbag reindex {path.name}` for a repaired copy, or "
            "pass --salvage to evaluate the intact chunks"
        )
    raw = _salvaged_messages(path)
    if not raw.messages:
        raise BagEvalError(f"{path}: {why}, and no intact message could be salvaged")
    note = (
        f"{why}: evaluated the {len(raw.messages)} messages of the intact chunks "
        f"(up to t={max(m[1] for m in raw.messages):.2f} s)"
    )
    wanted_set = set(wanted)
    raw.messages = [m for m in raw.messages if m[0] in wanted_set]
    raw.notes.append(note)
    return raw


def _listing(topics: Mapping[str, Sequence[str]]) -> str:
    return "\n  ".join(
        f"{name} ({', '.join(_ros1_name(k) for k in kinds)})"
        for name, kinds in sorted(topics.items())
    )


def _missing(topic: str, what: str, topics: Mapping[str, Sequence[str]], path: Path):
    return BagEvalError(
        f"{path}: topic {topic} ({what}) is not in the bag; its topics are:\n  {_listing(topics)}"
    )


def check_types(
    path: Path, names: TopicConfig, topics: Mapping[str, Sequence[str]], roles: Sequence[str]
) -> None:
    """A configured topic with a type the role cannot use is an error naming both types."""
    for role in roles:
        topic = names.topic(role)
        found = [k for k in topics.get(topic, []) if k not in EXPECTED_TYPES[role]]
        if found:
            expected = " or ".join(_ros1_name(k) for k in EXPECTED_TYPES[role])
            raise BagEvalError(
                f"{path}: topic {topic} has type {', '.join(_ros1_name(k) for k in found)}, "
                f"expected {expected} (is {FLAGS[role]} {topic} the right topic? "
                "`--list` shows every topic with its type)"
            )


def _goal_topics(names: TopicConfig) -> List[str]:
    return [names.goal] if names.goal else ["/move_base/goal", "/move_base_simple/goal"]


def _result_topic(goal_topic: str, names: TopicConfig) -> str:
    if names.result:
        return names.result
    return goal_topic.rsplit("/", 1)[0] + "/result"


_WHAT = {
    "odom": "odometry",
    "cmd_vel": "velocity commands",
    "scan": "laser scans",
    "goal": "goals",
    "result": "goal results",
    "costmap": "costmap",
    "costmap_updates": "costmap updates",
    "collision": "collision messages",
    "map": "static map",
    "plan": "global plans",
    "tf": "tf",
    "tf_static": "static tf",
}


def read_bag(
    path,
    topics: TopicConfig = TopicConfig(),
    salvage: bool = False,
    replay_inputs: bool = False,
    costmaps: bool = False,
) -> BagData:
    """The only stage that touches files: messages of the configured topics -> BagData.

    `replay_inputs`: the costmap is required (replay); `costmaps`: read it when the bag
    has it (the report's snapshots)."""
    path = Path(path)
    names = topics
    goal_topics = _goal_topics(names)
    roles = ["odom", "cmd_vel", "scan", "collision", "map", "plan", "tf", "tf_static"]
    if replay_inputs or costmaps:
        roles += ["costmap", "costmap_updates"]
    wanted = [names.topic(r) for r in roles] + goal_topics
    # The result topic depends on which goal topic the bag has: read every candidate.
    wanted += [_result_topic(g, names) for g in goal_topics]
    raw = _read_messages(path, wanted, salvage)
    bag_topics = raw.topics

    for role in names.explicit:
        topic = names.topic(role) if role != "goal" else names.goal
        if topic and topic not in bag_topics:
            raise _missing(topic, f"{_WHAT[role]}, from {FLAGS[role]}", bag_topics, path)
    goal_topic = next((g for g in goal_topics if g in bag_topics), "")
    check_types(path, names, bag_topics, roles)
    if goal_topic:
        check_types(path, replace(names, goal=goal_topic), bag_topics, ["goal"])
        result_topic = _result_topic(goal_topic, names)
        if result_topic in bag_topics:
            check_types(path, replace(names, result=result_topic), bag_topics, ["result"])
    goal_kind = ""
    if goal_topic:
        goal_kind = "action" if bag_topics[goal_topic][0].endswith("ActionGoal") else "simple"
    result_topic = _result_topic(goal_topic, names) if goal_topic else ""
    if names.pose_from == "odom" and names.odom not in bag_topics:
        raise _missing(names.odom, "odometry; or use --pose-from tf", bag_topics, path)
    if names.pose_from == "tf" and names.tf not in bag_topics:
        raise _missing(names.tf, "tf, for --pose-from tf", bag_topics, path)
    if replay_inputs and names.costmap not in bag_topics:
        raise _missing(names.costmap, "costmap, for --replay", bag_topics, path)

    missing: Dict[str, str] = {}
    for role in ("cmd_vel", "scan"):
        topic = names.topic(role)
        if topic not in bag_topics:
            missing[role] = f"no {topic} in the bag ({FLAGS[role]})"
        elif len(raw.times.get(topic, ())) == 0:
            missing[role] = f"{topic} has no messages"
    if not goal_topic:
        missing["goal"] = f"no {' or '.join(goal_topics)} in the bag"
    if names.collision not in bag_topics:
        missing["collision"] = f"no {names.collision} in the bag"

    odom, cmd, collisions, plans = [], [], [], []
    goals: List[GoalMsg] = []
    results: List[ResultMsg] = []
    tf_rows: List[TfRow] = []
    scans: List[ScanMsg] = []
    static_map, costmaps, patches = None, [], []
    odom_frame = ""
    for topic, t, msg in raw.messages:
        if topic == names.odom:
            pose, twist = msg.pose.pose, msg.twist.twist
            odom_frame = odom_frame or msg.header.frame_id.lstrip("/")
            odom.append(
                (
                    t,
                    pose.position.x,
                    pose.position.y,
                    _yaw(pose.orientation),
                    math.hypot(twist.linear.x, twist.linear.y),
                    twist.angular.z,
                    _stamp(msg.header),
                )
            )
        elif topic == names.cmd_vel:
            stamped = hasattr(msg, "twist")
            twist = msg.twist if stamped else msg
            stamp = _stamp(msg.header) if stamped else math.nan
            cmd.append((t, twist.linear.x, twist.angular.z, stamp))
        elif topic == names.scan:
            scans.append(
                ScanMsg(
                    t,
                    _stamp(msg.header),
                    msg.header.frame_id.lstrip("/"),
                    float(msg.angle_min),
                    float(msg.angle_increment),
                    float(msg.range_min),
                    float(msg.range_max),
                    np.asarray(msg.ranges, dtype=np.float32),
                )
            )
        elif topic == names.collision:
            points = list(getattr(msg, "points", []))
            p = (points[0].x, points[0].y) if points else (math.nan, math.nan)
            collisions.append((t, *p))
        elif topic in (names.tf, names.tf_static):
            static = topic == names.tf_static
            for tr in msg.transforms:
                q, p = tr.transform.rotation, tr.transform.translation
                tf_rows.append(
                    TfRow(
                        -math.inf if static else t,
                        -math.inf if static else _stamp(tr.header),
                        tr.header.frame_id.lstrip("/"),
                        tr.child_frame_id.lstrip("/"),
                        float(p.x),
                        float(p.y),
                        _yaw(q),
                    )
                )
        elif topic == names.map and static_map is None:
            static_map = _grid(msg, t)
        elif topic == names.plan:
            pts = np.array([[p.pose.position.x, p.pose.position.y] for p in msg.poses])
            plans.append((t, msg.header.frame_id.lstrip("/"), pts.reshape(-1, 2)))
        elif topic == goal_topic:
            stamp = _stamp(msg.header)
            if goal_kind == "action":
                target = msg.goal.target_pose
                goal_id = msg.goal_id.id
                if not math.isfinite(stamp):
                    stamp = _time(msg.goal_id.stamp) or math.nan
            else:
                target, goal_id = msg, f"simple-{len(goals)}"
            xy = (float(target.pose.position.x), float(target.pose.position.y))
            goals.append(GoalMsg(t, goal_id, xy, target.header.frame_id.lstrip("/"), stamp))
        elif topic == result_topic and goal_kind == "action":
            status = msg.status
            results.append(
                ResultMsg(t, status.goal_id.id, int(status.status), status.text, _stamp(msg.header))
            )
        elif topic == names.costmap:
            costmaps.append(_grid(msg, t))
        elif topic == names.updates_topic():
            data = np.asarray(msg.data, dtype=np.int8).reshape(int(msg.height), int(msg.width))
            patches.append(GridPatch(t, _stamp(msg.header), int(msg.x), int(msg.y), data))

    if goal_topic and not goals:
        missing["goal"] = f"{goal_topic} has no goal messages"
    if names.pose_from == "odom" and not odom:
        raise BagEvalError(f"{path}: {names.odom} has no messages")
    all_times = [t for times in raw.times.values() for t in (times[:1], times[-1:])]
    flat = np.concatenate(all_times) if all_times else np.zeros(0)
    notes = list(raw.notes)
    if raw.notes and raw.messages:  # salvaged: the intact part is all there is
        flat = np.array([m[1] for m in raw.messages])
    return BagData(
        path=str(path),
        topics=bag_topics,
        counts={k: len(v) for k, v in raw.times.items()},
        start=float(flat.min()) if flat.size else 0.0,
        end=float(flat.max()) if flat.size else 0.0,
        odom=_series(odom, ["x", "y", "yaw", "v", "w", "stamp"]),
        odom_frame=odom_frame or "odom",
        cmd=_series(cmd, ["v", "w", "stamp"]),
        scans=sorted(scans, key=lambda s: s.t),
        collisions=_series(collisions, ["x", "y"]),
        goals=sorted(goals, key=lambda g: g.t),
        results=sorted(results, key=lambda r: r.t),
        goal_kind=goal_kind,
        goal_topic=goal_topic,
        plans=plans,
        tf_rows=tf_rows,
        static_map=static_map,
        costmaps=costmaps,
        patches=patches,
        notes=notes,
        missing=missing,
    )


# --------------------------------------------------------------------------- --list

_SUGGEST = {
    "nav_msgs/msg/Odometry": "--odom",
    "geometry_msgs/msg/Twist": "--cmd-vel",
    "geometry_msgs/msg/TwistStamped": "--cmd-vel",
    "sensor_msgs/msg/LaserScan": "--scan",
    "move_base_msgs/msg/MoveBaseActionGoal": "--goal-topic",
    "geometry_msgs/msg/PoseStamped": "--goal-topic",
    "nav_msgs/msg/Path": "--plan",
}


def list_topics(path, names: TopicConfig = TopicConfig()) -> str:
    """The bag's topics with types, counts and rates, and the flags that would use them."""
    path = Path(path)
    raw = _read_messages(path, [], salvage=True)
    lines = [f"{path}:", f"  {'topic':<44} {'type':<40} {'msgs':>7} {'rate':>9}"]
    suggestions: Dict[str, List[str]] = {}
    for topic in sorted(raw.topics):
        times = raw.times.get(topic, np.zeros(0))
        span = float(times[-1] - times[0]) if len(times) > 1 else 0.0
        rate = f"{(len(times) - 1) / span:.1f} Hz" if span > 0 else "-"
        kinds = ", ".join(_ros1_name(k) for k in raw.topics[topic])
        lines.append(f"  {topic:<44} {kinds:<40} {len(times):>7} {rate:>9}")
        for kind in raw.topics[topic]:
            flag = _SUGGEST.get(kind)
            if flag == "--goal-topic" and not topic.endswith("/goal"):
                continue  # a PoseStamped that is not a goal (e.g. /planner/local_goal)
            if flag:
                suggestions.setdefault(flag, []).append(topic)
    defaults = {
        "--odom": names.odom,
        "--cmd-vel": names.cmd_vel,
        "--scan": names.scan,
        "--plan": names.plan,
        "--goal-topic": names.goal,
    }
    flags = []
    for flag in sorted(suggestions, key=list(defaults).index):
        topics = suggestions[flag]
        usual = _goal_topics(names) if flag == "--goal-topic" else [defaults[flag]]
        if not set(usual) & set(topics):
            flags.append(f"{flag} {topics[0]}")
            if len(topics) > 1:
                lines.append(f"  {flag}: also {', '.join(topics[1:])}")
    if "--goal-topic" not in suggestions:
        lines.append("  no goal topic: each bag is evaluated as segments (--segments)")
    lines.append(f"suggested: bag_eval {path.name}" + "".join(f" {f}" for f in flags))
    return "\n".join(lines)


# --------------------------------------------------------------------------- time


def clock_offset(stamps: np.ndarray, record: np.ndarray) -> float:
    """Median of header stamp - record time over the stamped messages (NaN without any)."""
    stamps = np.asarray(stamps, dtype=np.float64)
    ok = np.isfinite(stamps)
    return float(np.median(stamps[ok] - np.asarray(record)[ok])) if np.any(ok) else math.nan


def detect_bursts(
    record: np.ndarray, stamps: Optional[np.ndarray] = None
) -> Tuple[int, int, float]:
    """(bursts, messages in the largest, its record-time span s).

    A burst: 3 or more messages recorded closer together than a quarter of the stream's
    period (the median stamp interval, else the median record interval).
    """
    record = np.sort(np.asarray(record, dtype=np.float64))
    if len(record) < 3:
        return 0, 0, 0.0
    basis = record
    if stamps is not None:
        s = np.asarray(stamps, dtype=np.float64)
        s = np.sort(s[np.isfinite(s)])
        if len(s) >= 3:
            basis = s
    steps = np.diff(basis)
    steps = steps[steps > 0]
    if not len(steps):
        return 0, 0, 0.0
    period = float(np.median(steps))
    tight = np.diff(record) < period / 4.0
    bursts, largest, span = 0, 0, 0.0
    i = 0
    while i < len(tight):
        if not tight[i]:
            i += 1
            continue
        j = i
        while j < len(tight) and tight[j]:
            j += 1
        if j - i >= 2:  # 2 tight gaps = 3 messages
            bursts += 1
            if j - i + 1 > largest:
                largest, span = j - i + 1, float(record[j] - record[i])
        i = j
    return bursts, largest, span


@dataclass
class StreamClock:
    topic: str
    messages: int
    stamped: bool
    offset_s: float
    """Median header stamp - record time (NaN without stamps)."""
    aligned: bool
    """Whether the offset is taken off the stamps."""
    bursts: int
    largest_burst: int
    largest_burst_ms: float


@dataclass
class TimeBase:
    """Per stream: its clock offset and bursts; `axis` puts a stream on the record-time axis."""

    streams: Dict[str, StreamClock]
    notes: List[str]

    def shift(self, name: str) -> float:
        clock = self.streams.get(name)
        return clock.offset_s if clock is not None and clock.aligned else 0.0

    def axis(self, name: str, stamps: np.ndarray, record: np.ndarray) -> np.ndarray:
        """Stamps minus the stream's offset where stamped, else the record times."""
        stamps = np.asarray(stamps, dtype=np.float64)
        return np.where(np.isfinite(stamps), stamps - self.shift(name), record)


def timebase(data: BagData, names: TopicConfig, cfg: EvalConfig = EvalConfig()) -> TimeBase:
    # tf's clock and bursts from its busiest edge (a message may carry several transforms).
    edge_rows: Dict[str, List[TfRow]] = {}
    for r in data.tf_rows:
        if np.isfinite(r.t):
            edge_rows.setdefault(r.child, []).append(r)
    dynamic_tf = max(edge_rows.values(), key=len) if edge_rows else []
    grids = [(g.t, g.stamp) for g in data.costmaps] + [(p.t, p.stamp) for p in data.patches]
    sources = {
        "odom": (names.odom, data.odom.t, data.odom["stamp"]),
        "cmd_vel": (names.cmd_vel, data.cmd.t, data.cmd["stamp"]),
        "scan": (
            names.scan,
            np.array([s.t for s in data.scans]),
            np.array([s.stamp for s in data.scans]),
        ),
        "tf": (
            names.tf,
            np.array([r.t for r in dynamic_tf]),
            np.array([r.stamp for r in dynamic_tf]),
        ),
        "costmap": (
            names.costmap,
            np.array([g[0] for g in grids]),
            np.array([g[1] for g in grids]),
        ),
        # Goals and results are not periodic: their offsets matter (the windows' ends), bursts
        # do not.
        "goal": (
            data.goal_topic,
            np.array([g.t for g in data.goals]),
            np.array([g.stamp for g in data.goals]),
        ),
        "result": (
            _result_topic(data.goal_topic, names) if data.goal_topic else "",
            np.array([r.t for r in data.results]),
            np.array([r.stamp for r in data.results]),
        ),
    }
    streams, notes = {}, []
    for name, (topic, record, stamps) in sources.items():
        if len(record) == 0:
            continue
        record = np.asarray(record, dtype=np.float64)
        stamps = np.asarray(stamps, dtype=np.float64)
        stamped = bool(np.any(np.isfinite(stamps)))
        offset = clock_offset(stamps, record)
        if cfg.clock_offset is not None and stamped:
            offset, aligned = float(cfg.clock_offset), True
        else:
            aligned = stamped and abs(offset) > cfg.clock_tolerance
        bursts, largest, span = (
            detect_bursts(record, stamps) if name not in ("goal", "result") else (0, 0, 0.0)
        )
        streams[name] = StreamClock(
            topic, len(record), stamped, offset, aligned, bursts, largest, 1e3 * span
        )
        if aligned:
            ahead = "ahead of" if offset > 0 else "behind"
            how = "forced" if cfg.clock_offset is not None else "detected"
            notes.append(
                f"clock: {topic} header stamps are {abs(offset):.3f} s {ahead} record time "
                f"(median); aligned on it ({how})"
            )
        if bursts:
            how = (
                "derivatives use header stamps"
                if stamped
                else "no header stamps: its timing is record time and approximate"
            )
            notes.append(
                f"bursts: {topic} has {bursts} burst(s), the largest {largest} messages within "
                f"{1e3 * span:.0f} ms; {how}"
            )
    return TimeBase(streams, notes)


def build_tree(data: BagData, tb: TimeBase) -> TransformTree:
    """tf on the record-time axis (stamps minus the tf clock offset)."""
    grouped: Dict[str, Tuple[str, List[Tuple[float, float, float, float]]]] = {}
    shift = tb.shift("tf")
    for r in data.tf_rows:
        when = -math.inf
        if np.isfinite(r.t):  # /tf_static rows stay at -inf
            when = r.stamp - shift if np.isfinite(r.stamp) else r.t
        parent, rows = grouped.setdefault(r.child, (r.parent, []))
        rows.append((when, r.x, r.y, r.yaw))
    edges = {}
    for child, (parent, rows) in grouped.items():
        arr = np.asarray(sorted(rows), dtype=np.float64)
        edges[child] = (parent, arr[:, 0], arr[:, 1:])
    return TransformTree(edges)


# --------------------------------------------------------------------------- frames


def global_frame(data: BagData, names: TopicConfig, tree: Optional[TransformTree] = None) -> str:
    if names.global_frame:
        return names.global_frame
    goal_frame = next((g.frame for g in data.goals if g.frame), "")
    if goal_frame:
        return goal_frame
    if tree is not None and tree.can("map", data.odom_frame) and data.odom_frame != "map":
        return "map"
    return data.odom_frame if names.pose_from == "odom" else "map"


@dataclass
class Trajectory:
    """Robot poses on the record-time axis in two frames.

    `local`: the continuous frame (odometry), for distances; `world`: the global frame, for
    positions, goals and plots; `jump`: the localisation correction at each pose (m).
    """

    t: np.ndarray
    deriv_t: np.ndarray
    """Times for derivatives: header stamps (minus the offset), record times without them."""
    local: np.ndarray
    world: np.ndarray
    v: np.ndarray
    w: np.ndarray
    local_frame: str
    frame: str
    jump: np.ndarray
    stamped: bool
    notes: List[str]

    def __len__(self) -> int:
        return len(self.t)

    def index(self, t0: float, t1: float) -> np.ndarray:
        return np.nonzero((self.t >= t0) & (self.t <= t1))[0]

    def at(self, t: float) -> int:
        """Index of the newest pose at or before t (the first pose before the first)."""
        return int(np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, len(self.t) - 1))


def _increasing(t: np.ndarray) -> np.ndarray:
    """Mask keeping the first of samples with equal or decreasing times (sorted input)."""
    keep = np.ones(len(t), dtype=bool)
    last = -math.inf
    for i, value in enumerate(t):
        if value <= last:
            keep[i] = False
        else:
            last = value
    return keep


def _jumps(local: np.ndarray, world: np.ndarray) -> np.ndarray:
    """At each pose: how far the global -> local correction moved it since the last pose."""
    jump = np.zeros(len(local))
    if len(local) > 1:
        correction = compose(world, invert(local))
        predicted = compose(correction[:-1], local[1:])
        jump[1:] = np.hypot(world[1:, 0] - predicted[:, 0], world[1:, 1] - predicted[:, 1])
    return jump


def trajectory(data: BagData, names: TopicConfig, tb: TimeBase, tree: TransformTree) -> Trajectory:
    frame = global_frame(data, names, tree)
    notes: List[str] = []
    if names.pose_from == "tf":
        base = names.base_frame
        if base not in tree.edges:
            raise BagEvalError(f"{data.path}: tf has no transform to {base} (--pose-from tf)")
        local_frame = data.odom_frame if tree.can(data.odom_frame, base) else tree.parent(base)
        times = tree.edges[base][1]
        times = np.unique(times[np.isfinite(times)])
        if not len(times):
            raise BagEvalError(f"{data.path}: the tf to {base} is static (--pose-from tf)")
        local = tree.lookup(local_frame, base, times)
        world = tree.lookup(frame, base, times)
        if world is None:
            raise BagEvalError(f"{data.path}: tf has no chain {frame} -> {base}")
        v = np.zeros(len(times))
        w = np.zeros(len(times))
        if len(times) > 1:
            v = np.hypot(np.gradient(local[:, 0], times), np.gradient(local[:, 1], times))
            w = np.gradient(np.unwrap(local[:, 2]), times)
        stamped = "tf" in tb.streams and tb.streams["tf"].stamped
        return Trajectory(
            times,
            times,
            local,
            world,
            v,
            w,
            local_frame,
            frame,
            _jumps(local, world),
            stamped,
            notes,
        )
    odom = data.odom
    stamps = odom["stamp"]
    stamped = bool(np.all(np.isfinite(stamps))) and len(odom) > 0
    t = tb.axis("odom", stamps, odom.t)
    order = np.argsort(t, kind="stable")
    t = t[order]
    keep = _increasing(t)
    if not np.all(keep):
        notes.append(
            f"odometry: {int(np.sum(~keep))} messages with a repeated or older header stamp dropped"
        )
    idx = order[keep]
    t = t[keep]
    local = np.column_stack([odom["x"][idx], odom["y"][idx], odom["yaw"][idx]])
    link = tree.lookup(frame, data.odom_frame, t) if len(t) else None
    if link is None:
        if frame != data.odom_frame:
            notes.append(f"no tf {frame} -> {data.odom_frame}: odometry taken as {frame}")
        world = local.copy()
    else:
        world = compose(link, local)
    return Trajectory(
        t,
        t,
        local,
        world,
        odom["v"][idx],
        odom["w"][idx],
        data.odom_frame,
        frame,
        _jumps(local, world),
        stamped,
        notes,
    )


# --------------------------------------------------------------------------- windows


@dataclass
class Window:
    index: int
    kind: str
    """`goal` or `segment`."""
    t_start: float
    t_end: float
    goal: Optional[Tuple[float, float]] = None
    """In the global frame (transformed from the goal's own frame)."""
    goal_frame: str = ""
    goal_id: str = ""
    status: Optional[int] = None
    """Action result status; None without a result (simple goals, bag ended, preempted)."""
    text: str = ""
    cut_off: bool = False
    """The bag ends before the goal does (no result, no later goal): its outcome is unknown."""


def _goal_windows(
    data: BagData, tree: TransformTree, frame: str, tb: TimeBase
) -> Tuple[List[Window], List[str]]:
    """One window per goal, from the goal's header stamp to its result's: the times the
    client and the planner gave them, not when the recorder got them (which may be later by
    any transport delay, while the robot moves on)."""
    starts = tb.axis(
        "goal", np.array([g.stamp for g in data.goals]), np.array([g.t for g in data.goals])
    )
    ends = tb.axis(
        "result", np.array([r.stamp for r in data.results]), np.array([r.t for r in data.results])
    )
    results = {r.goal_id: (r, float(t)) for r, t in zip(data.results, ends)}
    order = np.argsort(starts, kind="stable")
    goals = [(data.goals[k], float(starts[k])) for k in order]
    out, notes = [], []
    for i, (goal, t_goal) in enumerate(goals):
        next_start = goals[i + 1][1] if i + 1 < len(goals) else data.end
        result, t_result = results.get(goal.goal_id, (None, math.nan))
        cut_off = False
        if result is not None and t_result <= next_start + 1e-9:
            end, status, text = t_result, result.status, result.text
        elif i + 1 < len(goals):
            end, status, text = next_start, None, "preempted by the next goal"
        else:
            end, status, text, cut_off = data.end, None, "bag ended", True
        xy = goal.xy
        source = goal.frame or frame
        if source != frame:
            link = tree.lookup(frame, source, np.array([t_goal]))
            if link is None:
                notes.append(
                    f"goal {i}: no tf {frame} -> {source}: its position is taken as {frame}"
                )
            else:
                p = compose(link, np.array([[xy[0], xy[1], 0.0]]))[0]
                xy = (float(p[0]), float(p[1]))
        window = Window(i, "goal", t_goal, end, xy, source, goal.goal_id, status, text, cut_off)
        out.append(window)
    return out, notes


def rest_mask(traj: Trajectory) -> np.ndarray:
    return (np.abs(traj.v) < REST_SPEED) & (np.abs(traj.w) < REST_TURN)


def rest_intervals(traj: Trajectory) -> List[Tuple[float, float]]:
    """(start, end) of each rest: from its first resting pose to the next moving pose."""
    rest = rest_mask(traj)
    out, i = [], 0
    while i < len(rest):
        if not rest[i]:
            i += 1
            continue
        j = i
        while j < len(rest) and rest[j]:
            j += 1
        end = traj.t[j] if j < len(rest) else traj.t[-1]
        out.append((float(traj.t[i]), float(end)))
        i = j
    return out


def _parse_segments(spec: str) -> List[Tuple[Optional[float], Optional[float]]]:
    out = []
    for part in spec.split(","):
        match = re.fullmatch(r"\s*([-+0-9.eE]*)\s*:\s*([-+0-9.eE]*)\s*", part)
        if not match:
            raise BagEvalError(
                f"--segments {spec!r}: expected whole, stops:SECONDS or START:END[,START:END...]"
            )
        try:
            a, b = (float(x) if x else None for x in match.groups())
        except ValueError:
            raise BagEvalError(
                f"--segments {spec!r}: {part!r} is not START:END in seconds"
            ) from None
        out.append((a, b))
    return out


def windows(
    data: BagData,
    traj: Trajectory,
    tree: TransformTree,
    cfg: EvalConfig = EvalConfig(),
    tb: Optional[TimeBase] = None,
) -> Tuple[List[Window], List[str]]:
    """Goals (segments `auto` with goals) or segments; notes say which and why. `tb`: the
    goals' and results' clocks (None: their stamps as they are)."""
    spec = cfg.segments.strip()
    if spec == "auto":
        if data.goals:
            return _goal_windows(data, tree, traj.frame, tb or TimeBase({}, []))
        why = data.missing.get("goal", "no goals")
        spec = "whole"
        notes = [f"no goals ({why}): the whole bag is one segment (see --segments)"]
    else:
        notes = [f"--segments {spec}: goals are not used"] if data.goals else []
    if spec == "whole":
        spans = [(data.start, data.end)]
    elif spec.startswith("stops:"):
        try:
            pause = float(spec.split(":", 1)[1])
        except ValueError:
            raise BagEvalError(f"--segments {spec!r}: stops:SECONDS needs a number") from None
        long_rests = [r for r in rest_intervals(traj) if r[1] - r[0] > pause]
        spans, t = [], data.start
        for a, b in long_rests:
            if a > t:
                spans.append((t, a))
            t = max(t, b)
        if t < data.end:
            spans.append((t, data.end))
        spans = [s for s in spans if len(traj.index(*s)) > 1]
        notes.append(f"--segments {spec}: {len(spans)} moving parts between rests > {pause:g} s")
    else:
        spans = []
        for a, b in _parse_segments(spec):
            t0 = data.start + (a if a is not None else 0.0)
            t1 = data.start + b if b is not None else data.end
            if not t0 < t1:
                raise BagEvalError(f"--segments {spec!r}: {a}:{b} is empty")
            spans.append((t0, min(t1, data.end)))
    return [Window(i, "segment", a, b) for i, (a, b) in enumerate(spans)], notes


# --------------------------------------------------------------------------- metrics


@dataclass
class Event:
    t: float
    kind: str
    """`collision`, `contact`, `near-miss`, `safety stop`, `jump`, `closest approach`."""
    x: float
    y: float
    value: float
    """Clearance (m) for contacts and near-misses, correction (m) for jumps."""
    scan: int = -1
    """Index into BagData.scans of the scan that shows it (-1: none)."""


@dataclass
class WindowMetrics:
    index: int
    kind: str
    outcome: str
    status: str
    t_start: float
    t_end: float
    duration_s: float
    path_length_m: float
    mean_speed: float
    moving_speed: float
    max_speed: float
    mean_abs_dw_per_s: float
    jerk_rms: float
    min_clearance_m: float
    near_misses: float
    collisions: float
    contacts: float
    stops: int
    time_at_rest_s: float
    safety_stops: float
    loc_jumps: int
    loc_correction_m: float
    goal_x: float
    goal_y: float
    final_distance_m: float
    reference_length_m: float
    barn_score: float
    start_x: float
    start_y: float
    end_x: float
    end_y: float
    collision_points: List[Tuple[float, float]] = field(default_factory=list)
    events: List[Event] = field(default_factory=list)
    na: Dict[str, str] = field(default_factory=dict)
    """Metric -> why it is n/a."""

    @property
    def success(self) -> bool:
        return self.outcome == "success"

    @property
    def time_s(self) -> float:
        return self.duration_s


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


def _stop_starts(v: np.ndarray, w: np.ndarray) -> List[int]:
    go = (np.asarray(v) != 0.0) | (np.asarray(w) != 0.0)
    starts, i = [], 1
    while i < len(go):
        if not go[i] and go[i - 1]:
            j = i
            while j < len(go) and not go[j]:
                j += 1
            if j < len(go):
                starts.append(i)
            i = j
        else:
            i += 1
    return starts


def safety_stops(v: np.ndarray, w: np.ndarray) -> int:
    """Zero commands after a non-zero one that are followed by a non-zero one again."""
    return len(_stop_starts(v, w))


@dataclass
class ScanClearance:
    t: np.ndarray
    clearance: np.ndarray
    """From the robot centre; inf when no valid return."""
    bearing: np.ndarray
    """Direction of the closest return in the base frame (rad; NaN when none)."""
    mounted: bool
    """Whether the laser's pose in the base frame came from tf."""


def scan_clearances(
    data: BagData, names: TopicConfig, tb: TimeBase, tree: TransformTree
) -> ScanClearance:
    stamps = np.array([s.stamp for s in data.scans], dtype=np.float64)
    t = tb.axis("scan", stamps, np.array([s.t for s in data.scans], dtype=np.float64))
    clearance = np.full(len(data.scans), np.inf)
    bearing = np.full(len(data.scans), np.nan)
    mounted = True
    mounts: Dict[str, Optional[Dict[int, np.ndarray]]] = {}  # one tf lookup per laser frame
    for frame in {s.frame for s in data.scans}:
        rows = np.array([i for i, s in enumerate(data.scans) if s.frame == frame])
        found = tree.lookup(names.base_frame, frame, t[rows]) if frame else None
        mounts[frame] = None if found is None else dict(zip(rows.tolist(), found))
    for i, scan in enumerate(data.scans):
        points = scan.points()
        by_scan = mounts[scan.frame]
        mount = None if by_scan is None else by_scan[i][None, :]
        if mount is None:
            mounted = False
        elif len(points):
            points = compose(mount, np.column_stack([points, np.zeros(len(points))]))[:, :2]
        if len(points):
            distance = np.hypot(points[:, 0], points[:, 1])
            k = int(np.argmin(distance))
            clearance[i] = float(distance[k])
            bearing[i] = math.atan2(points[k, 1], points[k, 0])
    return ScanClearance(t, clearance, bearing, mounted or not data.scans)


def _groups(times: np.ndarray, gap: float = EVENT_GAP_S) -> List[np.ndarray]:
    """Indices into `times` (sorted) split where consecutive times are more than gap apart."""
    if not len(times):
        return []
    cuts = np.nonzero(np.diff(times) > gap)[0] + 1
    return np.split(np.arange(len(times)), cuts)


def _driven_into(traj: Trajectory, t: float, bearing: float) -> bool:
    """Whether the robot drove towards a return at `bearing` (rad, base frame) at time t:
    its displacement over the last DRIVING_LOOKBACK_S, in its own frame, points within
    AHEAD_DEG of the return."""
    i = traj.at(t)
    j = traj.at(t - DRIVING_LOOKBACK_S)
    step = traj.local[i, :2] - traj.local[j, :2]
    if math.hypot(*step) < DRIVING_SPEED * DRIVING_LOOKBACK_S or not math.isfinite(bearing):
        return False
    heading = math.atan2(step[1], step[0]) - traj.local[i, 2]
    return math.cos(heading - bearing) > math.cos(math.radians(AHEAD_DEG))


@dataclass
class Context:
    """Everything window_metrics reads, computed once per bag."""

    data: BagData
    names: TopicConfig
    cfg: EvalConfig
    tb: TimeBase
    tree: TransformTree
    traj: Trajectory
    scans: ScanClearance
    cmd_t: np.ndarray
    top_speed: float
    speed_note: str


def window_metrics(window: Window, ctx: Context) -> WindowMetrics:
    """Metrics of one goal or segment, from arrays only."""
    data, cfg, traj = ctx.data, ctx.cfg, ctx.traj
    t0, t1 = window.t_start, window.t_end
    na: Dict[str, str] = {}
    idx = traj.index(t0, t1)
    if not len(idx):  # nothing in the window: the pose just before it stands still
        idx = np.array([traj.at(t0)])
    duration = t1 - t0
    local, world = traj.local[idx], traj.world[idx]
    length = path_length(local[:, :2])
    start, end = world[0, :2], world[-1, :2]
    v = traj.v[idx]
    jumps = traj.jump[idx[1:]] if len(idx) > 1 else np.zeros(0)
    big = np.nonzero(jumps > cfg.jump_threshold)[0] + 1
    events = [
        Event(
            float(traj.t[idx[k]]),
            "jump",
            float(world[k, 0]),
            float(world[k, 1]),
            float(traj.jump[idx[k]]),
        )
        for k in big
    ]

    # Rest and stops (odometry only).
    rest = rest_mask(traj)[idx]
    dt = np.diff(traj.t[idx])
    time_at_rest = float(np.sum(dt[rest[:-1]])) if len(idx) > 1 else 0.0
    stops = 0
    for a, b in rest_intervals(traj):
        moved_before = a > traj.t[0]
        if t0 < a <= t1 and b - a >= MIN_STOP_S and moved_before:
            stops += 1
    moving_time = duration - time_at_rest

    # Commands.
    cmd_keep = (ctx.cmd_t >= t0) & (ctx.cmd_t <= t1)
    cmd_t = ctx.cmd_t[cmd_keep]
    order = np.argsort(cmd_t, kind="stable")
    cmd_t, cmd_v, cmd_w = (
        cmd_t[order],
        data.cmd["v"][cmd_keep][order],
        data.cmd["w"][cmd_keep][order],
    )
    if "cmd_vel" in data.missing:
        na["mean_abs_dw_per_s"] = na["safety_stops"] = data.missing["cmd_vel"]
    elif len(cmd_t) < 2 or cmd_t[-1] <= cmd_t[0]:
        na["mean_abs_dw_per_s"] = f"{len(cmd_t)} command(s) in the window"
    dw = (
        float(np.sum(np.abs(np.diff(cmd_w))) / (cmd_t[-1] - cmd_t[0]))
        if "mean_abs_dw_per_s" not in na
        else math.nan
    )
    if window.kind != "goal" and "safety_stops" not in na:
        na["safety_stops"] = (
            "no goal: the commands are an operator's (a zero is letting go of the stick); see stops"
        )
    # The goal's last END_MARGIN_S (and the command at its end, which may be the next
    # goal's first) belong to move_base's sign-off.
    active = cmd_t < t1 - END_MARGIN_S
    n_safety = math.nan
    if "safety_stops" not in na:
        n_safety = safety_stops(cmd_v[active], cmd_w[active])
        for k in _stop_starts(cmd_v[active], cmd_w[active]):
            i = traj.at(cmd_t[active][k])
            events.append(
                Event(
                    float(cmd_t[active][k]),
                    "safety stop",
                    float(traj.world[i, 0]),
                    float(traj.world[i, 1]),
                    math.nan,
                )
            )

    # Derivatives.
    jerk = jerk_rms(traj.deriv_t[idx], v)
    odom_clock = ctx.tb.streams.get("tf" if ctx.names.pose_from == "tf" else "odom")
    if not traj.stamped and odom_clock is not None and odom_clock.bursts:
        na["jerk_rms"] = "poses have no header stamps and arrive in bursts: derivatives unreliable"
        jerk = math.nan
    elif not math.isfinite(jerk):
        na["jerk_rms"] = f"{len(idx)} pose(s) in the window"

    # Clearance, collisions, near-misses.
    keep = (ctx.scans.t >= t0) & (ctx.scans.t <= t1)
    scan_i = np.nonzero(keep)[0]
    scan_t, clearance = ctx.scans.t[scan_i], ctx.scans.clearance[scan_i]
    order = np.argsort(scan_t, kind="stable")
    scan_i, scan_t, clearance = scan_i[order], scan_t[order], clearance[order]
    hits = data.collisions.window(t0, t1)
    points = [(float(x), float(y)) for x, y in zip(hits["x"], hits["y"]) if np.isfinite(x)]
    n_collisions = 0.0
    for group in _groups(hits.t):
        k = group[0]
        x, y = hits["x"][k], hits["y"][k]
        if not np.isfinite(x):
            i = traj.at(hits.t[k])
            x, y = traj.world[i, 0], traj.world[i, 1]
        events.append(Event(float(hits.t[k]), "collision", float(x), float(y), math.nan))
        n_collisions += 1
    contacts, near = 0.0, 0.0
    if "scan" in data.missing:
        for key in ("min_clearance_m", "near_misses", "contacts"):
            na[key] = data.missing["scan"]
        min_clearance = math.nan
        if "collision" in data.missing:
            na["collisions"] = f"{data.missing['collision']} and {data.missing['scan']}"
            n_collisions = math.nan
    elif not len(scan_t):
        for key in ("min_clearance_m", "near_misses", "contacts"):
            na[key] = "no scan in the window"
        min_clearance = math.nan
    else:
        finite = clearance[np.isfinite(clearance)]
        min_clearance = float(np.min(finite)) if len(finite) else math.inf
        close = clearance < cfg.hit_distance()
        hit_times: List[float] = []
        for group in _groups(scan_t[close]):
            k = np.nonzero(close)[0][group]
            first = int(k[0])
            best = int(k[np.argmin(clearance[k])])
            i = traj.at(scan_t[first])
            x, y = float(traj.world[i, 0]), float(traj.world[i, 1])
            if _driven_into(traj, scan_t[first], float(ctx.scans.bearing[scan_i[first]])):
                kind = "collision"
                n_collisions += 1
                points.append((x, y))
            else:
                kind = "contact"
                contacts += 1
            hit_times.extend(scan_t[k].tolist())
            events.append(
                Event(float(scan_t[best]), kind, x, y, float(clearance[best]), int(scan_i[best]))
            )
        zone = (clearance < cfg.footprint_radius + cfg.near_miss_margin) & ~close
        for group in _groups(scan_t[zone]):
            k = np.nonzero(zone)[0][group]
            if any(abs(scan_t[j] - h) <= EVENT_GAP_S for j in k for h in hit_times):
                continue  # the approach to a contact is part of it
            best = int(k[np.argmin(clearance[k])])
            i = traj.at(scan_t[best])
            events.append(
                Event(
                    float(scan_t[best]),
                    "near-miss",
                    float(traj.world[i, 0]),
                    float(traj.world[i, 1]),
                    float(clearance[best]),
                    int(scan_i[best]),
                )
            )
            near += 1

    # Goal.
    goal = window.goal
    final = reference = barn = math.nan
    outcome, status = "", ""
    if window.kind == "goal" and goal is not None:
        final = math.hypot(end[0] - goal[0], end[1] - goal[1])
        plan = next((p for t, f, p in data.plans if t0 <= t <= t1 and len(p) > 1), None)
        reference = (
            path_length(plan)
            if plan is not None
            else math.hypot(goal[0] - start[0], goal[1] - start[1])
        )
        reached = (
            window.status == SUCCEEDED if window.status is not None else final <= cfg.goal_tolerance
        )
        hits_known = n_collisions if math.isfinite(n_collisions) else 0
        outcome = goal_outcome(
            reached, hits_known, duration > cfg.time_limit, finished=not window.cut_off
        )
        name = GOAL_STATUS_NAMES.get(window.status, "") if window.status is not None else ""
        status = (f"{name}: {window.text}" if name else window.text).strip(": ")
        if not math.isfinite(n_collisions):
            status += " (collisions not measured)"
        speed = cfg.max_speed if cfg.max_speed is not None else ctx.top_speed
        if outcome == "unfinished":
            na["barn_score"] = "unfinished: the bag ends before the goal does"
        elif speed and math.isfinite(speed) and speed > 0:
            barn = barn_score(
                goal_success(reached, hits_known, duration > cfg.time_limit),
                reference,
                duration,
                speed,
            )
        else:
            na["barn_score"] = ctx.speed_note or "no top speed"
    else:
        for key in ("final_distance_m", "reference_length_m", "barn_score"):
            na[key] = "no goal"
    events.sort(key=lambda e: e.t)
    return WindowMetrics(
        index=window.index,
        kind=window.kind,
        outcome=outcome,
        status=status,
        t_start=t0,
        t_end=t1,
        duration_s=duration,
        path_length_m=length,
        mean_speed=length / duration if duration > 0 else math.nan,
        moving_speed=length / moving_time if moving_time > 0 else math.nan,
        max_speed=float(np.max(np.abs(v))) if len(v) else math.nan,
        mean_abs_dw_per_s=dw,
        jerk_rms=jerk,
        min_clearance_m=min_clearance,
        near_misses=near if "near_misses" not in na else math.nan,
        collisions=n_collisions,
        contacts=contacts if "contacts" not in na else math.nan,
        stops=stops,
        time_at_rest_s=time_at_rest,
        safety_stops=n_safety,
        loc_jumps=len(big),
        loc_correction_m=float(np.sum(jumps)),
        goal_x=goal[0] if goal else math.nan,
        goal_y=goal[1] if goal else math.nan,
        final_distance_m=final,
        reference_length_m=reference,
        barn_score=barn,
        start_x=float(start[0]),
        start_y=float(start[1]),
        end_x=float(end[0]),
        end_y=float(end[1]),
        collision_points=points,
        events=events,
        na=na,
    )


@dataclass
class _GoalView:
    success: bool
    time_s: float
    path_length_m: float
    collisions: int


def _nanmean(values: Sequence[float]) -> float:
    arr = np.asarray([v for v in values if v is not None], dtype=np.float64)
    arr = arr[np.isfinite(arr)]
    return float(np.mean(arr)) if len(arr) else math.nan


def _nansum(values: Sequence[float]) -> float:
    arr = np.asarray(values, dtype=np.float64)
    return float(np.nansum(arr)) if np.any(np.isfinite(arr)) else math.nan


def summarize(rows: Sequence[WindowMetrics]) -> Dict[str, Any]:
    """One column of the table: goals (rates, BARN) or segments (totals), n/a reasons."""
    goals = [r for r in rows if r.kind == "goal"]
    n = len(rows)
    out: Dict[str, Any] = {"windows": n, "kind": "goals" if goals else "segments"}
    na: Dict[str, str] = {}
    if goals:
        # A goal the bag cut off has no outcome: rates and mean times are over the others.
        finished = [g for g in goals if g.outcome != "unfinished"]
        views = [
            _GoalView(
                g.success,
                g.duration_s,
                g.path_length_m,
                int(g.collisions) if math.isfinite(g.collisions) else 0,
            )
            for g in finished
        ]
        shared = summarize_goals(views)
        out.update(shared)
        out["unfinished"] = len(goals) - len(finished)
        for outcome in ("collision", "timeout", "aborted"):
            rate = sum(g.outcome == outcome for g in finished) / len(finished) if finished else None
            out[f"{outcome}_rate"] = rate
        if not finished:
            for key in ("success_rate", "collision_rate", "timeout_rate", "aborted_rate"):
                na[key] = "every goal is unfinished (the bag ends before its result)"
    duration = float(sum(r.duration_s for r in rows))
    total = float(sum(r.path_length_m for r in rows))
    clearances = [r.min_clearance_m for r in rows if math.isfinite(r.min_clearance_m)]
    out.update(
        duration_s=duration,
        total_path_m=total,
        mean_speed=total / duration if duration > 0 else math.nan,
        max_speed=max((r.max_speed for r in rows if math.isfinite(r.max_speed)), default=math.nan),
        mean_abs_dw_per_s=_nanmean([r.mean_abs_dw_per_s for r in rows]),
        jerk_rms=_nanmean([r.jerk_rms for r in rows]),
        min_clearance_m=min(clearances) if clearances else math.nan,
        near_misses=_nansum([r.near_misses for r in rows]),
        collisions=_nansum([r.collisions for r in rows]),
        contacts=_nansum([r.contacts for r in rows]),
        stops=int(sum(r.stops for r in rows)),
        time_at_rest_s=float(sum(r.time_at_rest_s for r in rows)),
        safety_stops=_nansum([r.safety_stops for r in rows]),
        loc_jumps=int(sum(r.loc_jumps for r in rows)),
        loc_correction_m=float(sum(r.loc_correction_m for r in rows)),
        barn_score=_nanmean([r.barn_score for r in rows]),
    )
    for key in {k for r in rows for k in r.na}:
        reasons = [r.na[key] for r in rows if key in r.na]
        if len(reasons) == n:
            na[key] = reasons[0]
    out["na"] = na
    return out


def top_speed(traj: Trajectory) -> float:
    return float(np.max(np.abs(traj.v))) if len(traj) else math.nan


def prepare(data: BagData, names: TopicConfig, cfg: EvalConfig = EvalConfig()) -> Context:
    tb = timebase(data, names, cfg)
    tree = build_tree(data, tb)
    traj = trajectory(data, names, tb, tree)
    scans = scan_clearances(data, names, tb, tree)
    cmd_t = tb.axis("cmd_vel", data.cmd["stamp"], data.cmd.t)
    speed = top_speed(traj)
    note = ""
    if cfg.max_speed is None:
        note = (
            f"BARN score: OT at the robot's top speed measured in the bag, {speed:.3f} m/s "
            "(--max-speed to set it)"
            if math.isfinite(speed) and speed > 0
            else "the robot never moved: no top speed for BARN's OT (--max-speed)"
        )
    return Context(data, names, cfg, tb, tree, traj, scans, cmd_t, speed, note)


def evaluate(data: BagData, names: TopicConfig, cfg: EvalConfig = EvalConfig()) -> Dict[str, Any]:
    ctx = prepare(data, names, cfg)
    spans, window_notes = windows(data, ctx.traj, ctx.tree, cfg, ctx.tb)
    rows = [window_metrics(w, ctx) for w in spans]
    notes = data.notes + ctx.tb.notes + ctx.traj.notes + window_notes
    for role in ("cmd_vel", "scan"):
        if role in data.missing:
            notes.append(f"{data.missing[role]}: metrics that need it are n/a")
    if not ctx.scans.mounted:
        notes.append("no tf from the laser to the base frame: the laser is taken at the centre")
    jumps = sum(r.loc_jumps for r in rows)
    if jumps:
        notes.append(
            f"localisation: {jumps} jump(s) > {cfg.jump_threshold:g} m in {ctx.traj.frame}; "
            f"distances are measured in {ctx.traj.local_frame}"
        )
    if any(r.kind == "goal" for r in rows) and ctx.speed_note:
        notes.append(ctx.speed_note)
    return {
        "bag": data.path,
        "frame": ctx.traj.frame,
        "local_frame": ctx.traj.local_frame,
        "notes": notes,
        "clock": {k: asdict(v) for k, v in ctx.tb.streams.items()},
        "summary": summarize(rows),
        "windows": rows,
        "trajectory": ctx.traj.world[:, :2],
        "context": ctx,
    }


# --------------------------------------------------------------------------- replay


def _patch(grid: np.ndarray, patch: GridPatch) -> None:
    h, w = patch.data.shape
    if patch.y + h <= grid.shape[0] and patch.x + w <= grid.shape[1]:
        grid[patch.y : patch.y + h, patch.x : patch.x + w] = patch.data


def costmap_at(data: BagData, t: float) -> Optional[GridData]:
    """The newest full costmap at or before record time t with its later updates applied."""
    full = [g for g in data.costmaps if g.t <= t]
    if not full:
        return None
    grid = full[-1]
    cells = grid.data.copy()
    stamp = grid.stamp
    for p in data.patches:
        if grid.t <= p.t <= t:
            _patch(cells, p)
            stamp = p.stamp
    return replace(grid, data=cells, stamp=stamp)


def _scan_view(ctx: Context, t: float, frame: str, robot_in_frame: np.ndarray):
    """(ScanView of the newest scan at or before t in `frame`, its stamp) or (None, None)."""
    from drl_local_planner.local_planner import ScanView

    k = int(np.searchsorted(ctx.scans.t, t, side="right")) - 1
    if k < 0 or not len(ctx.data.scans):
        return None, None
    scan = ctx.data.scans[k]
    mount = ctx.tree.lookup(ctx.names.base_frame, scan.frame, np.array([ctx.scans.t[k]]))
    laser = compose(robot_in_frame, mount if mount is not None else np.zeros((1, 3)))[0]
    view = ScanView(
        angle_min=scan.angle_min,
        angle_increment=scan.angle_increment,
        range_min=scan.range_min,
        range_max=scan.range_max,
        ranges=scan.ranges,
        laser_pose=(float(laser[0]), float(laser[1]), float(laser[2])),
        stamp=float(ctx.scans.t[k]),
    )
    return view, view.stamp


def replay(planner, ctx: Context, spans: Sequence[Window]) -> List[Dict[str, Any]]:
    """The planner's decision at every recorded cmd_vel inside a goal: list of row dicts.

    `planner` is a safety-wrapped ``local_planner.LocalPlanner`` (`make_core`), the one
    interface planner_node runs. Inputs at a command's record time t: the newest costmap
    (full grid with the updates after it applied), the newest odometry (velocity and, in
    the costmap frame, the pose), the newest global plan of the goal (else a straight line
    to the goal) in the costmap frame through the bag's tf, and the newest scan. `now` is
    t; the stamps the staleness guard judges are the header stamps on the record-time
    axis (clock offset taken off, see `timebase`), so a robot whose clock is ahead of the
    recorder's is not "stale" at every step.
    """
    from drl_local_planner.local_planner import PlannerInputs
    from drl_local_planner.planner import straight_path, transform_path

    data, tb, traj, tree = ctx.data, ctx.tb, ctx.traj, ctx.tree
    goals = [w for w in spans if w.kind == "goal"]
    if not data.costmaps:
        raise BagEvalError(f"{data.path}: no costmap message to replay")
    if not goals:
        raise BagEvalError(f"{data.path}: --replay needs goals (the planner drives to a goal)")
    events = sorted(
        [(g.t, 0, g) for g in data.costmaps] + [(p.t, 1, p) for p in data.patches],
        key=lambda e: (e[0], e[1]),
    )
    grid_shift = tb.shift("costmap")
    needs_scan = bool(getattr(planner, "needs_scan", False))
    rows = []
    grid, stamp, cells, next_event = None, None, None, 0
    for window in goals:
        first_plan = next(
            (p for pt, f, p in data.plans if window.t_start <= pt <= window.t_end), None
        )
        start = traj.world[traj.at(window.t_start), :2]
        planner.reset(
            window.goal, first_plan if first_plan is not None else straight_path(start, window.goal)
        )
        keep = (data.cmd.t >= window.t_start) & (data.cmd.t < window.t_end - 1e-9)
        for t, rec_v, rec_w in zip(data.cmd.t[keep], data.cmd["v"][keep], data.cmd["w"][keep]):
            while next_event < len(events) and events[next_event][0] <= t:
                ev_t, kind, item = events[next_event]
                next_event += 1
                if kind == 0:
                    grid, cells = item, item.data.copy()
                    stamp = item.stamp - grid_shift if np.isfinite(item.stamp) else ev_t
                elif grid is not None:
                    _patch(cells, item)
                    stamp = item.stamp - grid_shift if np.isfinite(item.stamp) else ev_t
            have_odom = len(traj) and traj.t[0] <= t
            row = {"t": t, "goal": window.index, "rec_v": rec_v, "rec_w": rec_w}
            if grid is None or not have_odom:
                decision = planner.stop(["no costmap or odometry yet"])
            else:
                i = traj.at(t)
                link = tree.lookup(grid.frame, traj.local_frame, np.array([t]))
                local = traj.local[i : i + 1]
                pose = compose(link, local) if link is not None else local
                in_goal = [(f, p) for pt, f, p in data.plans if window.t_start <= pt <= t]
                if in_goal:
                    plan_frame, path = in_goal[-1]
                else:
                    plan_frame, path = traj.frame, np.array([window.goal])
                to_grid = tree.lookup(grid.frame, plan_frame, np.array([t]))
                if to_grid is not None:
                    path = transform_path(path, tuple(to_grid[0]))
                if not in_goal:
                    path = straight_path(pose[0, :2], path[0])
                stamps = {"costmap": stamp, "odom": float(traj.t[i])}
                scan = None
                if needs_scan:
                    scan, stamps["scan"] = _scan_view(ctx, t, grid.frame, pose)
                decision = planner.decide(
                    PlannerInputs(
                        grid=cells,
                        resolution=grid.resolution,
                        origin=grid.origin,
                        robot_pose=tuple(float(x) for x in pose[0]),
                        velocity=(float(traj.v[i]), float(traj.w[i])),
                        plan=path,
                        now=float(t),
                        stamps=stamps,
                        scan=scan,
                    )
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


REPLAY_PLANNERS = ("d3qn", "dwa", "vfh", "ppo")


def make_core(model: Optional[str], footprint_radius: float, control_period: float,
              kind: str = "d3qn"):  # fmt: skip
    """The safety-wrapped planner `kind` (local_planner.make_local_planner), as the node runs
    it, with the bag's footprint radius and staleness timeouts of 0.5 s."""
    from drl_local_planner.local_planner import make_local_planner
    from drl_local_planner.safety import SafetyConfig

    safety = SafetyConfig(
        timeouts={"costmap": 0.5, "odom": 0.5},
        control_period=control_period,
        footprint_radius=footprint_radius,
    )
    options: Dict[str, Any] = {}
    if kind in ("dwa", "vfh"):
        options["robot_radius"] = footprint_radius
        model = None
    backend = {"backend": "numpy"} if kind == "d3qn" else {}
    try:
        return make_local_planner(kind, model=model, safety=safety, **backend, **options)
    except (OSError, ValueError) as err:
        what = f"--replay {model}" if model else f"--replay-planner {kind}"
        raise BagEvalError(f"{what}: cannot build the planner: {err}") from None


# --------------------------------------------------------------------------- output

_ROWS = [
    ("windows", "goals / segments", "{:.0f}", False),
    ("success_rate", "success rate", "{:.2f}", True),
    ("collision_rate", "collision rate", "{:.2f}", True),
    ("timeout_rate", "timeout rate", "{:.2f}", True),
    ("aborted_rate", "aborted rate", "{:.2f}", True),
    ("unfinished", "unfinished (bag ended first)", "{:.0f}", True),
    ("mean_time_s", "mean time (s)", "{:.2f}", True),
    ("mean_success_time_s", "mean time, successes (s)", "{:.2f}", True),
    ("duration_s", "duration (s)", "{:.2f}", False),
    ("total_path_m", "distance (m, odom)", "{:.2f}", False),
    ("mean_speed", "mean speed (m/s)", "{:.3f}", False),
    ("max_speed", "max speed (m/s)", "{:.3f}", False),
    ("mean_abs_dw_per_s", "|dw| per second (rad/s^2)", "{:.3f}", False),
    ("jerk_rms", "jerk RMS (m/s^3)", "{:.2f}", False),
    ("min_clearance_m", "min clearance (m)", "{:.3f}", False),
    ("near_misses", "near-misses", "{:.0f}", False),
    ("collisions", "collisions", "{:.0f}", False),
    ("contacts", "contacts (not driven into)", "{:.0f}", False),
    ("stops", "stops", "{:.0f}", False),
    ("time_at_rest_s", "time at rest (s)", "{:.1f}", False),
    ("safety_stops", "safety stops", "{:.0f}", False),
    ("loc_jumps", "localisation jumps", "{:.0f}", False),
    ("loc_correction_m", "localisation correction (m)", "{:.2f}", False),
    ("barn_score", "BARN score", "{:.3f}", True),
]
_REPLAY_ROWS = [
    ("steps", "replay steps", "{:.0f}"),
    ("mean_abs_dv", "replay mean |dv| (m/s)", "{:.3f}"),
    ("mean_abs_dw", "replay mean |dw| (rad/s)", "{:.3f}"),
    ("stop_go_agreement", "replay stop/go agreement", "{:.2f}"),
    ("safety_stop_rate", "replay safety-stop rate", "{:.2f}"),
]


def _fmt(template: str, value: Any) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    if isinstance(value, float) and math.isinf(value):
        return "inf"
    return template.format(value)


def _table_rows(results: Mapping[str, Mapping[str, Any]]) -> Tuple[List[List[str]], List[str]]:
    labels = list(results)
    any_goals = any(r["summary"]["kind"] == "goals" for r in results.values())
    rows = [["metric", *labels]]
    footnotes = []
    for key, name, template, goal_only in _ROWS:
        if goal_only and not any_goals:
            continue
        cells = []
        for label in labels:
            summary = results[label]["summary"]
            value = summary.get(key)
            if goal_only and summary["kind"] != "goals":
                cells.append("-")
                continue
            cell = _fmt(template, value)
            reason = summary["na"].get(key)
            if cell == "n/a" and reason:
                footnotes.append(f"{name} ({label}): n/a, {reason}")
            cells.append(cell)
        rows.append([name, *cells])
    if any("replay" in r for r in results.values()):
        for key, name, template in _REPLAY_ROWS:
            rows.append(
                [name, *(_fmt(template, results[b].get("replay", {}).get(key)) for b in labels)]
            )
    return rows, footnotes


def format_table(results: Mapping[str, Mapping[str, Any]]) -> str:
    """One row per metric, one column per bag (label -> evaluate() result); n/a reasons."""
    rows, footnotes = _table_rows(results)
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = [
        "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
        for r in rows
    ]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines + footnotes)


def _csv_value(value: Any) -> Any:
    return "n/a" if isinstance(value, float) and math.isnan(value) else value


def _window_rows(results: Mapping[str, Mapping[str, Any]]) -> List[Dict[str, Any]]:
    rows = []
    for label, result in results.items():
        start = result["context"].data.start
        for m in result["windows"]:
            row: Dict[str, Any] = {"bag": label}
            for key, value in asdict(m).items():
                if key in ("events", "na", "collision_points"):
                    continue
                row[key] = _csv_value(value)
            row["t_start_rel"] = m.t_start - start
            row["t_end_rel"] = m.t_end - start
            row["collision_points"] = " ".join(f"{x:.3f},{y:.3f}" for x, y in m.collision_points)
            row["events"] = "; ".join(
                f"{e.kind}@{e.t - start:.2f}s({e.value:.3f})" for e in m.events
            )
            row["na"] = "; ".join(f"{k}: {v}" for k, v in sorted(m.na.items()))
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
                "distance_frame": r["local_frame"],
                "notes": r["notes"],
                "clock": r["clock"],
                "summary": r["summary"],
                "replay": r.get("replay"),
                "windows": [asdict(g) for g in r["windows"]],
            }
            for label, r in results.items()
        ]
    }
    Path(path).write_text(json.dumps(_jsonable(out), indent=2) + "\n")


def write_markdown(
    path, results: Mapping[str, Mapping[str, Any]], images: Mapping[str, Sequence[str]] = {}
) -> None:
    """One page: the table, the notes, one line per goal or segment, the figures."""
    rows, footnotes = _table_rows(results)
    lines = ["# Bag evaluation", ""]
    lines.append("| " + " | ".join(rows[0]) + " |")
    lines.append("|" + "---|" * len(rows[0]))
    lines += ["| " + " | ".join(r) + " |" for r in rows[1:]]
    lines.append("")
    lines += [f"- {f}" for f in footnotes]
    for label, r in results.items():
        start = r["context"].data.start
        lines += [
            "",
            f"## {label}",
            "",
            f"`{r['bag']}`: positions in `{r['frame']}`, distances in `{r['local_frame']}`.",
            "",
        ]
        lines += [f"- {n}" for n in r["notes"]]
        lines += [
            "",
            "| # | kind | from (s) | to (s) | outcome | distance (m) | max speed (m/s) | "
            "min clearance (m) | near-misses | collisions | stops | jumps |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for m in r["windows"]:
            cells = [
                str(m.index),
                m.kind,
                f"{m.t_start - start:.1f}",
                f"{m.t_end - start:.1f}",
                m.outcome or "-",
                f"{m.path_length_m:.2f}",
                _fmt("{:.3f}", m.max_speed),
                _fmt("{:.3f}", m.min_clearance_m),
                _fmt("{:.0f}", m.near_misses),
                _fmt("{:.0f}", m.collisions),
                str(m.stops),
                str(m.loc_jumps),
            ]
            lines.append("| " + " | ".join(cells) + " |")
        for m in r["windows"]:
            for e in m.events:
                what = {"jump": f"correction {e.value:.3f} m", "safety stop": "zero command"}
                lines.append(
                    f"- {m.kind} {m.index}: {e.kind} at {e.t - start:.2f} s, "
                    f"({e.x:.2f}, {e.y:.2f}), " + what.get(e.kind, f"clearance {e.value:.3f} m")
                )
        lines += [""] + [f"![{Path(p).name}]({Path(p).name})" for p in images.get(label, [])]
    Path(path).write_text("\n".join(lines) + "\n")


# --------------------------------------------------------------------------- figures


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _shade(grid: GridData, ax, alpha: float = 1.0) -> None:
    h, w = grid.data.shape
    ox, oy = grid.origin
    res = grid.resolution
    shade = np.where(grid.data < 0, 0.5, 1.0 - grid.data / 100.0)
    ax.imshow(
        shade,
        cmap="gray",
        vmin=0,
        vmax=1,
        origin="lower",
        alpha=alpha,
        extent=(ox, ox + w * res, oy, oy + h * res),
        zorder=0,
    )


def _scan_world(ctx: Context, k: int) -> np.ndarray:
    """Scan k's returns in the global frame (robot pose at its time, laser mount from tf)."""
    scan = ctx.data.scans[k]
    t = ctx.scans.t[k]
    points = scan.points()
    if not len(points):
        return points
    pts = np.column_stack([points, np.zeros(len(points))])
    mount = ctx.tree.lookup(ctx.names.base_frame, scan.frame, np.array([t]))
    if mount is not None:
        pts = compose(mount, pts)
    pose = ctx.traj.world[ctx.traj.at(t)]
    return compose(pose, pts)[:, :2]


def _accumulated(ctx: Context, t0: float, t1: float, limit: int = 150) -> np.ndarray:
    idx = np.nonzero((ctx.scans.t >= t0) & (ctx.scans.t <= t1))[0]
    if len(idx) > limit:
        idx = idx[np.linspace(0, len(idx) - 1, limit).astype(int)]
    parts = [_scan_world(ctx, int(k)) for k in idx]
    parts = [p for p in parts if len(p)]
    return np.concatenate(parts) if parts else np.zeros((0, 2))


def _draw_track(ax, ctx: Context, idx: np.ndarray, colour: str, label: str, cfg: EvalConfig):
    """The path, broken at localisation jumps (drawn as dashed red hops, not driving)."""
    xy = ctx.traj.world[idx, :2]
    jump = ctx.traj.jump[idx] > cfg.jump_threshold
    jump[0] = False
    cuts = np.nonzero(jump)[0]
    pieces = np.split(np.arange(len(idx)), cuts)
    for n, piece in enumerate(pieces):
        ax.plot(
            xy[piece, 0], xy[piece, 1], "-", color=colour, lw=1.5, label=label if n == 0 else None
        )
    for n, k in enumerate(cuts):
        ax.annotate(
            "",
            xy=xy[k],
            xytext=xy[k - 1],
            arrowprops={"arrowstyle": "->", "color": "red", "ls": "--", "lw": 1.2},
        )
        if n == 0:
            ax.plot([], [], "--", color="red", label="localisation jump")


_EVENT_STYLE = {
    "collision": ("x", "red", "collision"),
    "contact": ("P", "purple", "contact (not driven into)"),
    "near-miss": ("^", "darkorange", "near-miss"),
}


def _bounds(points: Sequence[np.ndarray], margin: float = 0.6):
    pts = np.concatenate([np.atleast_2d(p) for p in points if len(np.atleast_2d(p))])
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
    size = max(hi - lo)
    centre = (lo + hi) / 2
    return (centre[0] - size / 2, centre[0] + size / 2), (
        centre[1] - size / 2,
        centre[1] + size / 2,
    )


def _snapshot(ax, ctx: Context, event: Event, start: float) -> None:
    """The scan (robot frame) or the costmap (its frame) at an event."""
    cfg = ctx.cfg
    grid = costmap_at(ctx.data, event.t) if ctx.data.costmaps else None
    if grid is not None:
        _shade(grid, ax)
        link = ctx.tree.lookup(grid.frame, ctx.traj.local_frame, np.array([event.t]))
        i = ctx.traj.at(event.t)
        local = ctx.traj.local[i : i + 1]
        pose = compose(link, local)[0] if link is not None else local[0]
        centre = pose[:2]
        ax.set_xlabel(f"x ({grid.frame}) [m]", fontsize=7)
    else:
        pose = np.zeros(3)
        centre = np.zeros(2)
        ax.set_xlabel("x forward (robot) [m]", fontsize=7)
    if event.scan >= 0:
        scan = ctx.data.scans[event.scan]
        pts = np.column_stack([scan.points(), np.zeros(len(scan.points()))])
        mount = ctx.tree.lookup(
            ctx.names.base_frame, scan.frame, np.array([ctx.scans.t[event.scan]])
        )
        if mount is not None and len(pts):
            pts = compose(mount, pts)
        if len(pts):
            pts = compose(pose, pts)
            ax.plot(pts[:, 0], pts[:, 1], ".", ms=2, color="tab:blue")
    plt = _plt()
    for radius, style, colour in [
        (cfg.footprint_radius, "-", "black"),
        (cfg.footprint_radius + cfg.near_miss_margin, ":", "darkorange"),
    ]:
        ax.add_patch(plt.Circle(tuple(centre), radius, fill=False, ls=style, color=colour))
    ax.annotate(
        "",
        xy=(centre[0] + 0.3 * math.cos(pose[2]), centre[1] + 0.3 * math.sin(pose[2])),
        xytext=tuple(centre),
        arrowprops={"arrowstyle": "->"},
    )
    span = 2.5
    ax.set_xlim(centre[0] - span, centre[0] + span)
    ax.set_ylim(centre[1] - span, centre[1] + span)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=6)
    ax.set_title(f"{event.kind} at {event.t - start:.1f} s: {event.value:.3f} m", fontsize=8)


def _closest_approach(ctx: Context, m: WindowMetrics) -> Optional[Event]:
    keep = np.nonzero((ctx.scans.t >= m.t_start) & (ctx.scans.t <= m.t_end))[0]
    finite = keep[np.isfinite(ctx.scans.clearance[keep])]
    if not len(finite):
        return None
    k = int(finite[np.argmin(ctx.scans.clearance[finite])])
    i = ctx.traj.at(ctx.scans.t[k])
    x, y = ctx.traj.world[i, :2]
    return Event(
        float(ctx.scans.t[k]),
        "closest approach",
        float(x),
        float(y),
        float(ctx.scans.clearance[k]),
        k,
    )


def plot_window_png(path, result: Mapping[str, Any], m: WindowMetrics) -> None:
    """One goal or segment: the map with the path, time plots, snapshots at its events."""
    plt = _plt()
    ctx: Context = result["context"]
    cfg, traj, data = ctx.cfg, ctx.traj, ctx.data
    start = data.start
    shots = [e for e in m.events if e.kind in _EVENT_STYLE][:3]
    if not shots:
        closest = _closest_approach(ctx, m)
        shots = [closest] if closest is not None else []
    fig = plt.figure(figsize=(13, 9))
    grid = fig.add_gridspec(
        4, 3, height_ratios=[1, 1, 1, 1.15], hspace=0.45, wspace=0.28, bottom=0.07
    )
    ax_map = fig.add_subplot(grid[0:3, 0:2])
    ax_v = fig.add_subplot(grid[0, 2])
    ax_w = fig.add_subplot(grid[1, 2], sharex=ax_v)
    ax_c = fig.add_subplot(grid[2, 2], sharex=ax_v)

    idx = traj.index(m.t_start, m.t_end)
    if not len(idx):
        idx = np.array([traj.at(m.t_start)])
    xy = traj.world[idx, :2]
    extra = [xy]
    if math.isfinite(m.goal_x):
        extra.append(np.array([[m.goal_x, m.goal_y]]))
    has_map = data.static_map is not None and data.static_map.frame in ("", traj.frame)
    cloud = np.zeros((0, 2)) if has_map else _accumulated(ctx, m.t_start, m.t_end)
    if len(cloud):  # the walls around the path, up to 3 m from it
        lo, hi = xy.min(axis=0) - 3.0, xy.max(axis=0) + 3.0
        extra.append(cloud[np.all((cloud >= lo) & (cloud <= hi), axis=1)])
    xlim, ylim = _bounds(extra)
    if has_map:
        _shade(data.static_map, ax_map)
        background = "map"
    else:
        if len(cloud):
            hist, _, _ = np.histogram2d(cloud[:, 0], cloud[:, 1], bins=160, range=[xlim, ylim])
            ax_map.imshow(
                np.where(hist.T > 0, 0.15, 1.0),
                cmap="gray",
                vmin=0,
                vmax=1,
                origin="lower",
                extent=(*xlim, *ylim),
                zorder=0,
            )
            background = "occupancy accumulated from the scans"
        else:
            background = "no map, no scan"
    _draw_track(ax_map, ctx, idx, "tab:blue", "path", cfg)
    ax_map.plot(*xy[0], "o", mfc="none", color="green", ms=8, label="start")
    ax_map.plot(*xy[-1], "s", mfc="none", color="black", ms=7, label="end")
    if math.isfinite(m.goal_x):
        ax_map.plot(
            m.goal_x, m.goal_y, "*", ms=15, color="gold", mec="black", label=f"goal ({m.outcome})"
        )
    seen = set()
    for e in m.events:
        if e.kind in _EVENT_STYLE:
            marker, colour, name = _EVENT_STYLE[e.kind]
            ax_map.plot(
                e.x, e.y, marker, color=colour, ms=10, mew=2, label=None if name in seen else name
            )
            seen.add(name)
    ax_map.set_xlim(*xlim)
    ax_map.set_ylim(*ylim)
    ax_map.set_aspect("equal")
    ax_map.set_xlabel(f"x ({traj.frame}) [m]")
    ax_map.set_ylabel("y [m]")
    handles, names = ax_map.get_legend_handles_labels()
    fig.legend(
        handles,
        names,
        loc="lower center",
        ncol=len(names),
        fontsize=8,
        frameon=False,
        bbox_to_anchor=(0.5, 0.0),
    )
    ax_map.set_title(f"background: {background}", fontsize=8)

    t = traj.t[idx] - start
    ax_v.plot(t, traj.v[idx], color="tab:blue", lw=1, label="odom")
    keep = (ctx.cmd_t >= m.t_start) & (ctx.cmd_t <= m.t_end)
    if np.any(keep):
        ax_v.step(
            ctx.cmd_t[keep] - start,
            data.cmd["v"][keep],
            where="post",
            color="gray",
            lw=0.8,
            label="cmd_vel",
        )
        ax_w.step(
            ctx.cmd_t[keep] - start,
            np.abs(data.cmd["w"][keep]),
            where="post",
            color="gray",
            lw=0.8,
            label="cmd_vel",
        )
    ax_w.plot(t, np.abs(traj.w[idx]), color="tab:purple", lw=1, label="odom")
    ax_v.set_ylabel("speed [m/s]", fontsize=8)
    ax_w.set_ylabel("|w| [rad/s]", fontsize=8)
    for ax in (ax_v, ax_w):
        ax.legend(fontsize=6, loc="upper right")
    keep = (ctx.scans.t >= m.t_start) & (ctx.scans.t <= m.t_end)
    if np.any(keep):
        c = np.where(np.isfinite(ctx.scans.clearance[keep]), ctx.scans.clearance[keep], np.nan)
        ax_c.plot(ctx.scans.t[keep] - start, c, color="tab:green", lw=1, label="clearance")
        ax_c.axhline(cfg.footprint_radius, color="black", lw=0.8, label="footprint")
        ax_c.axhline(
            cfg.footprint_radius + cfg.near_miss_margin,
            color="darkorange",
            ls=":",
            lw=0.8,
            label="near-miss",
        )
        ax_c.set_ylim(0, max(1.5, cfg.footprint_radius * 3))
    else:
        ax_c.text(
            0.5,
            0.5,
            "clearance n/a: " + m.na.get("min_clearance_m", ""),
            fontsize=7,
            ha="center",
            va="center",
            transform=ax_c.transAxes,
            wrap=True,
        )
    for a, b in rest_intervals(traj):
        if b >= m.t_start and a <= m.t_end and b - a >= MIN_STOP_S:
            for ax in (ax_v, ax_w, ax_c):
                ax.axvspan(max(a, m.t_start) - start, min(b, m.t_end) - start, color="0.9", lw=0)
    for e in m.events:
        if e.kind in _EVENT_STYLE:
            ax_c.axvline(e.t - start, color=_EVENT_STYLE[e.kind][1], lw=0.8, ls="--")
        elif e.kind == "safety stop":
            ax_v.axvline(e.t - start, color="red", lw=0.8, ls="--")
        elif e.kind == "jump":
            ax_v.axvline(e.t - start, color="magenta", lw=0.8, ls=":")
    if any(e.kind == "safety stop" for e in m.events):
        ax_v.plot([], [], "--", color="red", lw=0.8, label="safety stop")
        ax_v.legend(fontsize=6, loc="upper right")
    ax_c.set_xlim(m.t_start - start, m.t_end - start)
    ax_c.set_ylabel("clearance [m]", fontsize=8)
    ax_c.set_xlabel("time since bag start [s] (grey: at rest)", fontsize=8)
    ax_c.legend(fontsize=6, loc="upper right")
    for ax in (ax_v, ax_w, ax_c):
        ax.tick_params(labelsize=7)

    if shots:
        for k, e in enumerate(shots):
            _snapshot(fig.add_subplot(grid[3, k]), ctx, e, start)
        if len(shots) == 1 and shots[0].kind == "closest approach":
            ax = fig.add_subplot(grid[3, 1:])
            ax.axis("off")
            ax.text(
                0.02,
                0.5,
                "no collision, contact or near-miss:\nthe scan at the closest approach",
                ha="left",
                va="center",
                fontsize=9,
            )
    else:
        ax = fig.add_subplot(grid[3, :])
        ax.axis("off")
        ax.text(0.5, 0.5, "no scan: no snapshot", ha="center", va="center", fontsize=9)

    what = f"goal {m.index}: {m.outcome} ({m.status})" if m.kind == "goal" else f"segment {m.index}"
    fig.suptitle(
        f"{Path(result['bag']).name}  {what}\n"
        f"{m.t_start - start:.1f}-{m.t_end - start:.1f} s, {m.path_length_m:.2f} m in "
        f"{traj.local_frame}, max {_fmt('{:.2f}', m.max_speed)} m/s, min clearance "
        f"{_fmt('{:.2f}', m.min_clearance_m)} m, {m.loc_jumps} localisation jump(s)",
        fontsize=10,
    )
    fig.savefig(path, dpi=90, bbox_inches="tight")
    plt.close(fig)


def plot_png(path, results: Mapping[str, Mapping[str, Any]]) -> None:
    """Overview: every bag's path; one panel per global frame (frames never share axes)."""
    plt = _plt()
    frames: Dict[str, List[str]] = {}
    for label, r in results.items():
        frames.setdefault(r["frame"], []).append(label)
    fig, axes = plt.subplots(1, len(frames), figsize=(7 * len(frames), 7), squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    k = 0
    for ax, (frame, labels) in zip(axes[0], frames.items()):
        tracks = []
        for label in labels:
            r = results[label]
            ctx: Context = r["context"]
            static = ctx.data.static_map
            if static is not None and static.frame in ("", frame) and not tracks:
                _shade(static, ax)
            colour = colours[k % len(colours)]
            k += 1
            _draw_track(ax, ctx, np.arange(len(ctx.traj)), colour, label, ctx.cfg)
            tracks.append(ctx.traj.world[:, :2])
            for m in r["windows"]:
                if math.isfinite(m.goal_x):
                    ax.plot(
                        m.goal_x,
                        m.goal_y,
                        "*",
                        color=colour,
                        ms=12,
                        mec="black" if m.outcome == "success" else colour,
                    )
                    tracks.append(np.array([[m.goal_x, m.goal_y]]))
                for e in m.events:
                    if e.kind in _EVENT_STYLE:
                        marker, c, _ = _EVENT_STYLE[e.kind]
                        ax.plot(e.x, e.y, marker, color=c, ms=8, mew=2)
        xlim, ylim = _bounds(tracks)
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        ax.set_xlabel(f"x ({frame}) [m]")
        ax.set_ylabel("y [m]")
        ax.set_aspect("equal")
        ax.set_title("paths (* goal, x collision, ^ near-miss, red dashes: jumps)", fontsize=9)
        ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _slug(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", label).strip("_")


def write_report(folder, results: Mapping[str, Mapping[str, Any]]) -> List[Path]:
    """summary.md, windows.csv, metrics.json, overview.png and one PNG per goal/segment."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    images: Dict[str, List[str]] = {}
    written = []
    for label, r in results.items():
        for m in r["windows"]:
            stem = _slug(label[:-4] if label.endswith(".bag") else label)
            png = folder / f"{stem}_{m.kind}{m.index}.png"
            plot_window_png(png, r, m)
            images.setdefault(label, []).append(str(png))
            written.append(png)
    plot_png(folder / "overview.png", results)
    write_csv(folder / "windows.csv", _window_rows(results))
    write_json(folder / "metrics.json", results)
    write_markdown(folder / "summary.md", results, images)
    return written + [
        folder / n for n in ("overview.png", "windows.csv", "metrics.json", "summary.md")
    ]


# --------------------------------------------------------------------------- CLI


def _labels(paths: Sequence[str]) -> List[str]:
    names = [Path(p).name for p in paths]
    if len(set(names)) == len(names):
        return names
    return [str(Path(p).parent.name + "/" + Path(p).name) for p in paths]


_TOPIC_FLAGS = [
    ("odom", "--odom"),
    ("cmd_vel", "--cmd-vel"),
    ("goal", "--goal-topic"),
    ("result", "--result-topic"),
    ("scan", "--scan"),
    ("costmap", "--costmap"),
    ("costmap_updates", "--costmap-updates"),
    ("collision", "--collision"),
    ("map", "--map"),
    ("plan", "--plan"),
    ("tf", "--tf"),
    ("tf_static", "--tf-static"),
]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="bag_eval",
        description="Navigation metrics from ROS 1 bags of any robot: per goal (move_base) or "
        "per segment (teleop, no goals); one column per bag.",
    )
    p.add_argument("bags", nargs="+", metavar="BAG")
    p.add_argument(
        "--list",
        action="store_true",
        help="print each bag's topics, types and rates, and the flags to use",
    )
    d = TopicConfig()
    for role, flag in _TOPIC_FLAGS:
        default = d.topic(role) if role not in ("goal", "result", "costmap_updates") else ""
        p.add_argument(
            flag,
            dest=role,
            default=None,
            metavar="TOPIC",
            help=f"default: {default or '(see below)'}",
        )
    p.add_argument("--pose-from", choices=("odom", "tf"), default=d.pose_from)
    p.add_argument("--base-frame", default=d.base_frame)
    p.add_argument(
        "--global-frame",
        default=d.global_frame,
        help="frame of positions and goals (default: the goals' frame, else map)",
    )
    e = EvalConfig()
    p.add_argument(
        "--segments",
        default=e.segments,
        help="auto (goals, else the whole bag), whole, START:END[,...] (s from the "
        "bag start) or stops:N (cut at rests longer than N s)",
    )
    p.add_argument("--goal-tolerance", type=float, default=e.goal_tolerance)
    p.add_argument(
        "--footprint-radius",
        type=float,
        default=e.footprint_radius,
        help="the robot's radius (m): near-miss zone, replay footprint",
    )
    p.add_argument(
        "--collision-distance",
        type=float,
        default=None,
        help="a clearance below this while driving is a collision (default: the footprint radius)",
    )
    p.add_argument("--near-miss-margin", type=float, default=e.near_miss_margin)
    p.add_argument("--time-limit", type=float, default=e.time_limit)
    p.add_argument(
        "--max-speed",
        type=float,
        default=None,
        help="m/s for BARN's optimal time (default: the top speed in the bag)",
    )
    p.add_argument(
        "--clock-tolerance",
        type=float,
        default=e.clock_tolerance,
        help="median |stamp - record time| above which a clock offset is aligned",
    )
    p.add_argument(
        "--clock-offset",
        type=float,
        default=None,
        help="force this offset (s, stamp - record time) for every stamped topic",
    )
    p.add_argument("--jump-threshold", type=float, default=e.jump_threshold)
    p.add_argument(
        "--salvage",
        action="store_true",
        help="read the intact chunks of a truncated or unindexed bag",
    )
    p.add_argument(
        "--report", metavar="DIR", help="summary.md, CSV, JSON and one PNG per goal or segment"
    )
    p.add_argument("--csv", help="one row per goal or segment")
    p.add_argument("--json")
    p.add_argument("--png", help="overview of every bag's path")
    p.add_argument(
        "--replay",
        metavar="MODEL",
        help="replay the bag through the planner (a d3qn or ppo checkpoint)",
    )
    p.add_argument(
        "--replay-planner",
        choices=REPLAY_PLANNERS,
        default=None,
        help="which planner replays (default d3qn; dwa and vfh take no model)",
    )
    p.add_argument("--replay-csv", help="per-step replay rows")
    p.add_argument("--control-period", type=float, default=0.2, help="replay's safety period")
    return p


def topic_config(args: argparse.Namespace) -> TopicConfig:
    given = {role: getattr(args, role) for role, _ in _TOPIC_FLAGS if getattr(args, role)}
    return TopicConfig(
        **given,
        pose_from=args.pose_from,
        base_frame=args.base_frame,
        global_frame=args.global_frame,
        explicit=tuple(sorted(given)),
    )


def eval_config(args: argparse.Namespace) -> EvalConfig:
    for name in ("footprint_radius", "goal_tolerance", "time_limit", "near_miss_margin"):
        if not getattr(args, name) > 0:
            raise BagEvalError(f"--{name.replace('_', '-')} must be > 0, not {getattr(args, name)}")
    if args.max_speed is not None and not args.max_speed > 0:
        raise BagEvalError(f"--max-speed must be > 0, not {args.max_speed}")
    return EvalConfig(
        goal_tolerance=args.goal_tolerance,
        footprint_radius=args.footprint_radius,
        collision_distance=args.collision_distance,
        near_miss_margin=args.near_miss_margin,
        time_limit=args.time_limit,
        max_speed=args.max_speed,
        clock_tolerance=args.clock_tolerance,
        clock_offset=args.clock_offset,
        jump_threshold=args.jump_threshold,
        segments=args.segments,
    )


def run(args: argparse.Namespace, out=None) -> Dict[str, Dict[str, Any]]:
    out = out or sys.stdout
    names = topic_config(args)
    if args.list:
        for bag in args.bags:
            print(list_topics(bag, names), file=out)
        return {}
    cfg = eval_config(args)
    core = None
    if args.replay or args.replay_planner:
        kind = args.replay_planner or "d3qn"
        core = make_core(args.replay, cfg.footprint_radius, args.control_period, kind)
    results, steps = {}, []
    for label, bag in zip(_labels(args.bags), args.bags):
        data = read_bag(
            bag,
            names,
            salvage=args.salvage,
            replay_inputs=core is not None,
            costmaps=bool(args.report),
        )
        result = evaluate(data, names, cfg)
        if core is not None:
            ctx = result["context"]
            spans, _ = windows(data, ctx.traj, ctx.tree, replace(cfg, segments="auto"), ctx.tb)
            rows = replay(core, ctx, spans)
            result["replay"] = replay_summary(rows)
            steps += [{"bag": label, **r} for r in rows]
        results[label] = result
        for note in result["notes"]:
            print(f"note: {label}: {note}", file=sys.stderr)
    print(format_table(results), file=out)
    if args.csv:
        write_csv(args.csv, _window_rows(results))
    if args.json:
        write_json(args.json, results)
    if args.png:
        plot_png(args.png, results)
    if args.report:
        write_report(args.report, results)
        print(f"report: {Path(args.report) / 'summary.md'}", file=out)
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
