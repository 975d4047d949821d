"""Hypothesis strategies for ROS 1 messages and service requests (the fuzz tests' inputs).

Three kinds, mixed by :func:`fuzz_inputs`:

- :func:`any_message`: every field drawn from the whole range of its type (NaN and Inf
  floats, extreme integers, random strings and stamps, arrays of any length), built from the
  message class's own slot types, so a field added to a message is fuzzed without a change
  here;
- :func:`mutated`: a valid message (what the node gets from a healthy graph) with one to
  three of its fields, at any depth, replaced by such values: these pass the first checks
  and reach the code behind them;
- hand-made ones where the interesting cases are too rare at random: occupancy grids whose
  data length matches width x height (:func:`occupancy_grids`), laser scans with consistent
  angles (:func:`laser_scans`).

A :class:`Context` carries what a graph knows: its frame names and its clock, so stamps can
be near "now" (fresh, slightly old, slightly in the future) as well as anywhere.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from typing import Any, Callable, List, Sequence, Tuple

from hypothesis import strategies as st

__all__ = [
    "Context",
    "any_message",
    "field_values",
    "fuzz_examples",
    "fuzz_inputs",
    "laser_scans",
    "leaf_paths",
    "mutated",
    "occupancy_grids",
]

UINT32_MAX = 2**32 - 1
INT_RANGES = {
    "int8": (-(2**7), 2**7 - 1),
    "byte": (-(2**7), 2**7 - 1),
    "uint8": (0, 2**8 - 1),
    "char": (0, 2**8 - 1),
    "int16": (-(2**15), 2**15 - 1),
    "uint16": (0, 2**16 - 1),
    "int32": (-(2**31), 2**31 - 1),
    "uint32": (0, UINT32_MAX),
    "int64": (-(2**63), 2**63 - 1),
    "uint64": (0, 2**64 - 1),
}
BYTE_ARRAYS = ("uint8", "char")
"""genpy keeps uint8[] and char[] as bytes."""
MAX_PRIMITIVE_ARRAY = 64
MAX_MESSAGE_ARRAY = 3


def fuzz_examples(default: int) -> int:
    """Examples per fuzzed input: FUZZ_EXAMPLES from the environment, else `default`."""
    text = os.environ.get("FUZZ_EXAMPLES", "").strip()
    if not text:
        return default
    try:
        value = int(text)
    except ValueError:
        raise ValueError(f"FUZZ_EXAMPLES must be a whole number, got {text!r}") from None
    if value < 1:
        raise ValueError(f"FUZZ_EXAMPLES must be >= 1, got {value}")
    return value


@dataclass
class Context:
    """What the graph under test knows: frame names and the clock its stamps are in."""

    now: Callable[[], Any]
    """The graph's current time as a genpy Time (wall time or its sim clock)."""
    frames: Sequence[str] = ("map", "odom", "base_link", "laser")
    near_offsets: Tuple[float, ...] = field(default=(0.0, -0.1, -0.3, -1.0, 0.2, 1.0, -100.0))
    """Seconds added to now for the 'near now' stamps (fresh, old, in the future)."""


def _strings(ctx: Context):
    known = list(ctx.frames) + ["/" + f for f in ctx.frames] + [""]
    return st.one_of(st.sampled_from(known), st.text(st.characters(codec="ascii"), max_size=12))


def _times(ctx: Context, kind: str):
    import genpy

    if kind == "duration":
        return st.builds(
            genpy.Duration,
            secs=st.integers(-(2**31), 2**31 - 1),
            nsecs=st.integers(0, 999_999_999),
        )

    def near(offset: float, jitter: float):
        t = ctx.now().to_sec() + offset + jitter
        return genpy.Time.from_sec(max(t, 0.0))

    anywhere = st.builds(
        genpy.Time, secs=st.integers(0, UINT32_MAX), nsecs=st.integers(0, 999_999_999)
    )
    close = st.builds(
        near, st.sampled_from(ctx.near_offsets), st.floats(-0.05, 0.05, allow_nan=False)
    )
    return st.one_of(st.just(genpy.Time(0)), close, anywhere)


def _parse(slot_type: str) -> Tuple[str, bool, int]:
    """'float64[36]' -> ('float64', True, 36); 'int8[]' -> ('int8', True, -1)."""
    match = re.fullmatch(r"(.+?)\[(\d*)\]", slot_type)
    if not match:
        return slot_type, False, 0
    return match.group(1), True, int(match.group(2)) if match.group(2) else -1


def _message_class(type_name: str):
    import roslib.message

    if type_name == "Header":
        type_name = "std_msgs/Header"
    cls = roslib.message.get_message_class(type_name)
    if cls is None:
        raise LookupError(f"no message class for {type_name!r} (is the workspace sourced?)")
    return cls


PRIMITIVES = {"float32", "float64", "bool", "string", "time", "duration", *INT_RANGES}


def _scalar(base: str, ctx: Context):
    if base in ("float32", "float64"):
        return st.floats(width=32 if base == "float32" else 64)
    if base in INT_RANGES:
        lo, hi = INT_RANGES[base]
        return st.integers(lo, hi)
    if base == "bool":
        return st.booleans()
    if base == "string":
        return _strings(ctx)
    if base in ("time", "duration"):
        return _times(ctx, base)
    return None


def field_values(slot_type: str, ctx: Context, depth: int = 0):
    """Any value of a message field of ROS type `slot_type` ('float64', 'int8[]',
    'geometry_msgs/Pose', 'string[]', 'float64[36]', ...)."""
    base, is_array, length = _parse(slot_type)
    if is_array:
        if base in BYTE_ARRAYS:
            if length >= 0:
                return st.binary(min_size=length, max_size=length)
            return st.binary(max_size=MAX_PRIMITIVE_ARRAY)
        element = field_values(base, ctx, depth + 1)
        if length >= 0:
            return st.lists(element, min_size=length, max_size=length)
        limit = MAX_PRIMITIVE_ARRAY if base in PRIMITIVES else MAX_MESSAGE_ARRAY
        return st.lists(element, max_size=limit)
    scalar = _scalar(base, ctx)
    if scalar is not None:
        return scalar
    return any_message(_message_class(base), ctx, depth + 1)


def any_message(cls, ctx: Context, depth: int = 0):
    """A message (or service request) of class `cls`, every field drawn from its whole range."""
    if depth > 8:
        raise RecursionError(f"{cls._type}: message nesting deeper than 8")
    return st.builds(
        cls,
        **{
            name: field_values(slot_type, ctx, depth)
            for name, slot_type in zip(cls.__slots__, cls._slot_types)
        },
    )


Path_ = Tuple[Any, ...]


def leaf_paths(msg) -> List[Tuple[Path_, str]]:
    """(path, ROS type) of every field of `msg` one can replace: primitives, whole arrays,
    and the fields of each message inside an array (by index)."""
    out: List[Tuple[Path_, str]] = []

    def walk(obj, prefix: Path_) -> None:
        for name, slot_type in zip(obj.__slots__, obj._slot_types):
            path = (*prefix, name)
            base, is_array, _ = _parse(slot_type)
            value = getattr(obj, name)
            if is_array:
                out.append((path, slot_type))
                if base not in PRIMITIVES:
                    for i, item in enumerate(value):
                        walk(item, (*path, i))
            elif base in PRIMITIVES:  # time and duration too: not walked into
                out.append((path, slot_type))
            else:
                walk(value, path)

    walk(msg, ())
    return out


def _set_path(msg, path: Path_, value) -> None:
    target = msg
    for key in path[:-1]:
        target = target[key] if isinstance(key, int) else getattr(target, key)
    key = path[-1]
    if isinstance(key, int):
        target[key] = value
    else:
        setattr(target, key, value)


def mutated(template: Callable[[], Any], ctx: Context, max_fields: int = 3):
    """`template()` (a valid message, built at draw time) with 1..max_fields fields replaced."""

    @st.composite
    def build(draw):
        msg = template()
        paths = leaf_paths(msg)
        if not paths:  # a message without fields (std_srvs/Empty)
            return msg
        # Replacing a whole array first and then a field inside it would index a new list.
        chosen = draw(st.lists(st.sampled_from(paths), min_size=1, max_size=max_fields))
        for path, slot_type in sorted(set(chosen), key=lambda p: len(p[0]), reverse=True):
            _set_path(msg, path, draw(field_values(slot_type, ctx)))
        return msg

    return build()


def fuzz_inputs(cls, template: Callable[[], Any], ctx: Context, *extra):
    """The strategy of one fuzzed input: any message, a mutated valid one, and `extra`."""
    return st.one_of(any_message(cls, ctx), mutated(template, ctx), *extra)


# ------------------------------------------------------------------------ hand-made strategies


@st.composite
def occupancy_grids(draw, ctx: Context, max_side: int = 70):
    """nav_msgs/OccupancyGrid: half with a data length that matches width x height (random
    cells, odd resolutions and origins), half with any length."""
    from nav_msgs.msg import OccupancyGrid

    width = draw(st.integers(0, max_side))
    height = draw(st.integers(0, max_side))
    cells = width * height if draw(st.booleans()) else draw(st.integers(0, 400))
    msg = OccupancyGrid()
    msg.header.frame_id = draw(st.sampled_from([*ctx.frames, "", "nowhere"]))
    msg.header.stamp = draw(_times(ctx, "time"))
    msg.info.width, msg.info.height = width, height
    msg.info.resolution = draw(st.one_of(st.sampled_from([0.05, 0.1]), st.floats(width=32)))
    msg.info.origin.position.x = draw(st.one_of(st.floats(-10.0, 10.0), st.floats()))
    msg.info.origin.position.y = draw(st.floats(-10.0, 10.0))
    msg.info.origin.orientation.w = 1.0
    msg.data = draw(
        st.lists(st.integers(-128, 127), min_size=cells, max_size=cells)
        | st.lists(st.sampled_from([-1, 0, 50, 99, 100]), min_size=cells, max_size=cells)
    )
    return msg


@st.composite
def laser_scans(draw, ctx: Context, max_beams: int = 300):
    """sensor_msgs/LaserScan: half with consistent angles (angle_max = angle_min +
    increment * (n - 1), or off by one beam), half with any angles; any ranges and limits."""
    from sensor_msgs.msg import LaserScan

    n = draw(st.integers(0, max_beams))
    floats = st.floats(width=32)
    if draw(st.booleans()):
        a0 = draw(st.floats(-7.0, 7.0, width=32))
        inc = draw(st.floats(-0.125, 0.125, width=32))
        a1 = a0 + inc * max(n - 1, 0) + draw(st.sampled_from([0.0, inc, 1.0]))
    else:
        a0, inc, a1 = draw(floats), draw(floats), draw(floats)
    msg = LaserScan()
    msg.header.stamp = draw(_times(ctx, "time"))
    msg.header.frame_id = draw(st.sampled_from([*ctx.frames, "", "nowhere"]))
    msg.angle_min, msg.angle_increment, msg.angle_max = a0, inc, a1
    msg.range_min, msg.range_max = draw(floats), draw(floats)
    msg.ranges = draw(
        st.lists(floats, min_size=n, max_size=n)
        | st.lists(
            st.sampled_from([math.inf, -math.inf, math.nan, 0.0, 0.5, 3.0, 20.0]),
            min_size=n,
            max_size=n,
        )
    )
    msg.intensities = draw(st.lists(floats, max_size=3))
    return msg
