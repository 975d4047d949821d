"""ros_grid: OccupancyGrid / OccupancyGridUpdate / LaserScan conversions and their validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import rospy
from map_msgs.msg import OccupancyGridUpdate
from nav_msgs.msg import OccupancyGrid
from sensor_msgs.msg import LaserScan

from box2d_sim.config import ConfigError, load_dataclass
from drl_local_planner.ros_grid import (
    Grid,
    GridError,
    ScanError,
    apply_update,
    grid_from_msg,
    grid_to_msg,
    scan_from_msg,
    update_to_msg,
)


def _values(h: int = 3, w: int = 4) -> np.ndarray:
    # Distinct values -1..(h*w - 2), row-major, so every cell is recognisable.
    return (np.arange(h * w) - 1).reshape(h, w).astype(np.int8)


def _msg(h: int = 3, w: int = 4) -> OccupancyGrid:
    return grid_to_msg(_values(h, w), 0.05, (1.5, -2.0), "odom", rospy.Time(12, 500000000))


def test_round_trip_grid_to_msg_to_grid():
    msg = _msg()
    assert (msg.info.width, msg.info.height) == (4, 3)
    assert msg.info.origin.orientation.w == 1.0
    assert msg.data[4 * 1 + 2] == _values()[1, 2]  # index my * width + mx
    grid = grid_from_msg(msg, known_frames={"odom", "map"})
    assert isinstance(grid, Grid)
    assert grid.data.dtype == np.int8 and grid.data.shape == (3, 4)
    np.testing.assert_array_equal(grid.data, _values())
    assert grid.resolution == pytest.approx(0.05)
    assert grid.origin == (1.5, -2.0)
    assert grid.frame_id == "odom"
    assert grid.stamp == pytest.approx(12.5)
    assert (grid.width, grid.height) == (4, 3)


@pytest.mark.parametrize(
    "data",
    [
        lambda v: tuple(int(x) for x in v.ravel()),  # what rospy deserialises
        lambda v: v.ravel().tolist(),
        lambda v: v.ravel().tobytes(),
        lambda v: v.ravel(),
    ],
)
def test_data_as_tuple_list_bytes_or_array(data):
    msg = _msg()
    msg.data = data(_values())
    np.testing.assert_array_equal(grid_from_msg(msg).data, _values())


def test_serialised_message_round_trip():
    from io import BytesIO

    buffer = BytesIO()
    _msg().serialize(buffer)
    decoded = OccupancyGrid().deserialize(buffer.getvalue())
    np.testing.assert_array_equal(grid_from_msg(decoded).data, _values())


def test_leading_slash_frame_is_normalised():
    msg = _msg()
    msg.header.frame_id = "/odom"
    assert grid_from_msg(msg, known_frames={"odom"}).frame_id == "odom"


def _broken(change) -> OccupancyGrid:
    msg = _msg()
    change(msg)
    return msg


def _set(path: str, value):
    def change(msg):
        obj = msg
        *parents, last = path.split(".")
        for name in parents:
            obj = getattr(obj, name)
        setattr(obj, last, value)

    return change


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (_set("data", [0] * 11), r"len\(data\) is 11, expected 12"),
        (_set("data", [0] * 13), r"len\(data\) is 13, expected 12"),
        (_set("info.width", 0), "width and height must be > 0"),
        (_set("info.height", 0), "width and height must be > 0"),
        (_set("info.resolution", 0.0), "resolution must be finite and > 0"),
        (_set("info.resolution", -0.1), "resolution must be finite and > 0"),
        (_set("info.resolution", float("nan")), "resolution must be finite and > 0"),
        (_set("info.resolution", float("inf")), "resolution must be finite and > 0"),
        (_set("data", [0] * 11 + [101]), "value 101 is outside -1..100"),
        (_set("data", [-2] + [0] * 11), "value -2 is outside -1..100"),
        (_set("data", [0] * 11 + [300]), "value 300 is outside -1..100"),
        (_set("data", [0.5] * 12), "must be integers"),
        (_set("info.origin.position.x", float("nan")), "origin position must be finite"),
        (_set("info.origin.position.y", float("inf")), "origin position must be finite"),
        (_set("info.origin.orientation.w", 0.0), "not a unit quaternion"),
        (_set("info.origin.orientation.w", 2.0), "not a unit quaternion"),
        (_set("info.origin.orientation.z", float("nan")), "not a unit quaternion"),
        (
            lambda m: (
                _set("info.origin.orientation.z", math.sin(0.25))(m),
                _set("info.origin.orientation.w", math.cos(0.25))(m),
            ),
            r"rotation must be the identity, got yaw 0\.5 ",
        ),
        (_set("header.frame_id", ""), "frame_id is empty"),
        (_set("header.frame_id", "/"), "frame_id is empty"),
        (_set("header.frame_id", "base_footprint"), "'base_footprint' is not a known frame"),
    ],
)
def test_malformed_grid_is_rejected_with_reason(change, match):
    with pytest.raises(GridError, match=match):
        grid_from_msg(_broken(change), known_frames={"odom", "map"})


def test_unknown_frame_only_checked_when_frames_given():
    msg = _broken(_set("header.frame_id", "somewhere"))
    assert grid_from_msg(msg).frame_id == "somewhere"


def _update(x, y, w, h, data, frame="odom", stamp_s=13) -> OccupancyGridUpdate:
    msg = OccupancyGridUpdate()
    msg.header.frame_id = frame
    msg.header.stamp = rospy.Time(stamp_s)
    msg.x, msg.y, msg.width, msg.height = x, y, w, h
    msg.data = list(data)
    return msg


def test_apply_update_patches_cells_row_major():
    grid = grid_from_msg(_msg())
    patched = apply_update(grid, _update(1, 1, 2, 2, [100, 99, 50, -1]))
    expected = _values().copy()
    # grid[y0 + j, x0 + i] = data[j * w + i]
    expected[1, 1], expected[1, 2] = 100, 99
    expected[2, 1], expected[2, 2] = 50, -1
    np.testing.assert_array_equal(patched.data, expected)
    assert patched.stamp == 13.0
    assert (patched.origin, patched.frame_id, patched.resolution) == (
        grid.origin,
        grid.frame_id,
        grid.resolution,
    )
    np.testing.assert_array_equal(grid.data, _values())  # the input is not modified


def test_apply_update_whole_grid_and_empty_update():
    grid = grid_from_msg(_msg())
    whole = apply_update(grid, _update(0, 0, 4, 3, [7] * 12))
    assert (whole.data == 7).all()
    empty = apply_update(grid, _update(0, 0, 0, 0, [], stamp_s=20))
    np.testing.assert_array_equal(empty.data, grid.data)
    assert empty.stamp == 20.0


@pytest.mark.parametrize(
    ("update", "match"),
    [
        (_update(3, 0, 2, 1, [0, 0]), "leaves the 4x3 grid"),
        (_update(0, 2, 1, 2, [0, 0]), "leaves the 4x3 grid"),
        (_update(-1, 0, 1, 1, [0]), "must be >= 0"),
        (_update(0, 0, 2, 2, [0, 0, 0]), r"len\(data\) is 3, expected 4"),
        (_update(0, 0, 1, 1, [101]), "value 101 is outside -1..100"),
        (_update(0, 0, 1, 1, [0], frame="map"), "frame_id 'map' is not the grid's 'odom'"),
    ],
)
def test_malformed_update_is_rejected(update, match):
    with pytest.raises(GridError, match=match):
        apply_update(grid_from_msg(_msg()), update)


def test_update_to_msg_region_and_empty():
    values = _values()
    msg = update_to_msg(values, (1, 0, 3, 2), "odom", rospy.Time(5))
    assert (msg.x, msg.y, msg.width, msg.height) == (1, 0, 3, 2)
    assert list(msg.data) == values[0:2, 1:4].ravel().tolist()
    round_trip = apply_update(grid_from_msg(_msg()), msg)
    np.testing.assert_array_equal(round_trip.data, values)
    empty = update_to_msg(values, None, "odom", rospy.Time(5))
    assert (empty.width, empty.height, list(empty.data)) == (0, 0, [])
    with pytest.raises(GridError, match="leaves"):
        update_to_msg(values, (2, 0, 3, 1), "odom", rospy.Time(5))


# --- LaserScan -------------------------------------------------------------------------------


def _scan(n: int = 5, **fields) -> LaserScan:
    msg = LaserScan()
    msg.header.frame_id = "laser"
    msg.angle_min = -math.pi / 2
    msg.angle_increment = math.pi / (n - 1)
    msg.angle_max = math.pi / 2
    msg.range_min, msg.range_max = 0.05, 10.0
    msg.ranges = [1.0] * n
    for key, value in fields.items():
        setattr(msg, key, value)
    return msg


def test_scan_from_msg_keeps_non_finite_ranges():
    scan = scan_from_msg(_scan(ranges=[1.0, float("nan"), float("inf"), -float("inf"), 0.01]))
    assert scan.ranges.dtype == np.float32 and scan.ranges.size == 5
    assert np.isnan(scan.ranges[1]) and np.isposinf(scan.ranges[2])
    assert scan.angle_min == pytest.approx(-math.pi / 2)
    assert scan.angle_increment == pytest.approx(math.pi / 4)
    assert (scan.range_min, scan.range_max) == (pytest.approx(0.05), 10.0)


def test_scan_off_by_one_beam_is_accepted():
    assert scan_from_msg(_scan(ranges=[1.0] * 6)).ranges.size == 6


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"angle_min": float("nan")}, "angle_min must be finite"),
        ({"angle_max": float("inf")}, "angle_max must be finite"),
        ({"angle_increment": float("nan")}, "angle_increment must be finite"),
        ({"angle_increment": 0.0}, "angle_increment is 0"),
        ({"range_min": -0.1}, "range_min must be finite and >= 0"),
        ({"range_min": float("nan")}, "range_min must be finite and >= 0"),
        ({"range_max": 0.05}, "range_max must be finite and > range_min"),
        ({"range_max": float("inf")}, "range_max must be finite and > range_min"),
        ({"ranges": []}, "ranges is empty"),
        ({"ranges": [1.0] * 50}, "50 ranges, but angle_min"),
        ({"ranges": [1.0] * 3}, "3 ranges, but angle_min"),
        ({"intensities": [1.0] * 4}, "4 intensities for 5 ranges"),
        (
            {"angle_increment": 0.5, "angle_max": -math.pi / 2 + 0.5 * 19, "ranges": [1.0] * 20},
            "more than a full turn",
        ),
    ],
)
def test_malformed_scan_is_rejected(fields, match):
    with pytest.raises(ScanError, match=match):
        scan_from_msg(_scan(**fields))


# --- params ----------------------------------------------------------------------------------


def test_load_dataclass_names_unknown_and_bad_keys():
    from drl_local_planner.costmap_node import CostmapNodeParams

    params = load_dataclass(CostmapNodeParams, {"sensors": ["a", "b"], "width": 4}, "~")
    assert params.sensors == ["a", "b"] and params.width == 4.0
    assert params.costmap_config().width_cells == 40
    with pytest.raises(ConfigError, match="~robot_raduis: unknown key"):
        load_dataclass(CostmapNodeParams, {"robot_raduis": 0.3}, "~")
    with pytest.raises(ConfigError, match="~resolution: expected a number"):
        load_dataclass(CostmapNodeParams, {"resolution": "fine"}, "~")
    with pytest.raises(ConfigError, match=r"~sensors\[1\]: expected a string"):
        load_dataclass(CostmapNodeParams, {"sensors": ["scan", 3]}, "~")
    with pytest.raises(ConfigError, match=r"~width .* multiple of resolution"):
        load_dataclass(CostmapNodeParams, {"width": 6.05}, "~")
    with pytest.raises(ConfigError, match="~sensor_timeout: must be finite and > 0"):
        load_dataclass(CostmapNodeParams, {"sensor_timeout": 0.0}, "~")
    with pytest.raises(ConfigError, match="~footprint"):
        load_dataclass(CostmapNodeParams, {"footprint": [[0.1, 0.1], [0.2]]}, "~")
