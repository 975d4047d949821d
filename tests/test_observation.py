"""Observation builder: orientation, values, footprint, history, local goal, input checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drl_local_planner.actions import ActionTable, ActionTableError
from drl_local_planner.observation import (
    Observation,
    ObservationBuilder,
    ObservationConfig,
    ObservationError,
    egocentric_map,
    footprint_mask,
    local_goal,
    observation_to_image,
)

# 10 x 10 m grid at 0.1 m, origin (0, 0): cell (mx, my) = grid[my, mx] spans
# x in [mx / 10, (mx + 1) / 10). The robot stands at the centre of cell (50, 50).
ROBOT = (5.05, 5.05)
NO_FOOTPRINT = ObservationConfig(footprint_value=0.0)


def empty_grid(n: int = 100) -> np.ndarray:
    return np.zeros((n, n), dtype=np.int8)


def lethal_pixels(image: np.ndarray) -> list:
    return [tuple(int(i) for i in p) for p in np.argwhere(image == 1.0)]


# --------------------------------------------------------------------------- actions


def test_action_table_is_v_major_and_matches_the_paper():
    table = ActionTable()
    arr = table.as_array()
    assert arr.shape == (28, 2)
    assert table[0] == (0.0, -0.9)
    assert table[3] == (0.0, 0.0)
    assert table[7] == (0.2, -0.9)
    assert table[27] == (0.6, 0.9)
    assert table.index_of(0.4, 0.3) == 2 * 7 + 4
    np.testing.assert_allclose(arr[10], [0.2, 0.0])
    assert ActionTable.from_dict(table.to_dict()) == table


def test_action_table_errors():
    with pytest.raises(ActionTableError, match=r"outside 0\.\.27"):
        ActionTable().command(28)
    with pytest.raises(ActionTableError, match=r"^action_table\.x: unknown key"):
        ActionTable.from_dict({"v_values": [0.1], "w_values": [0.0], "x": 1})
    with pytest.raises(ActionTableError, match="w_values must be finite"):
        ActionTable(w_values=[0.0, float("nan")])


# --------------------------------------------------------------------------- orientation


def test_obstacle_ahead_is_above_the_centre():
    grid = empty_grid()
    grid[50, 60] = 100  # 1 m ahead along +x
    image = egocentric_map(grid, 0.1, (0.0, 0.0), (*ROBOT, 0.0), NO_FOOTPRINT)
    assert image.dtype == np.float32 and image.shape == (60, 60)
    assert lethal_pixels(image) == [(20, 30)]


def test_obstacle_left_is_left_of_the_centre():
    grid = empty_grid()
    grid[60, 50] = 100  # 1 m to the left along +y
    image = egocentric_map(grid, 0.1, (0.0, 0.0), (*ROBOT, 0.0), NO_FOOTPRINT)
    assert lethal_pixels(image) == [(30, 20)]


def test_rotating_the_robot_rotates_the_map():
    grid = empty_grid()
    grid[50, 60] = 100  # world +x
    grid[60, 50] = 50  # world +y
    # facing +y: world +x is on the robot's right, world +y straight ahead
    image = egocentric_map(grid, 0.1, (0.0, 0.0), (*ROBOT, math.pi / 2), NO_FOOTPRINT)
    assert lethal_pixels(image) == [(30, 40)]
    assert image[20, 30] == pytest.approx(0.5)
    # facing -x: world +x is behind
    image = egocentric_map(grid, 0.1, (0.0, 0.0), (*ROBOT, math.pi), NO_FOOTPRINT)
    assert lethal_pixels(image) == [(40, 30)]
    assert image[30, 40] == pytest.approx(0.5)


def test_origin_offset_and_finer_grid_resolution():
    # 0.05 m grid, origin (-2.5, -2.5): the robot at (0.025, 0.025) is in cell (50, 50);
    # 1 m ahead is x = 1.025 -> cell 70
    grid = empty_grid()
    grid[50, 70] = 100
    image = egocentric_map(grid, 0.05, (-2.5, -2.5), (0.025, 0.025, 0.0), NO_FOOTPRINT)
    assert lethal_pixels(image) == [(20, 30)]


def _reference_map(grid, res, origin, pose, cfg):
    """Straightforward per-pixel lookup, for the property test; also the boundary margin."""
    c = cfg.centre
    r, u = np.meshgrid(np.arange(cfg.size), np.arange(cfg.size), indexing="ij")
    x = (c - r) * cfg.resolution
    y = (c - u) * cfg.resolution
    cos, sin = math.cos(pose[2]), math.sin(pose[2])
    fx = (pose[0] + cos * x - sin * y - origin[0]) / res
    fy = (pose[1] + sin * x + cos * y - origin[1]) / res
    mx, my = np.floor(fx).astype(int), np.floor(fy).astype(int)
    inside = (mx >= 0) & (mx < grid.shape[1]) & (my >= 0) & (my < grid.shape[0])
    vals = np.full(mx.shape, -1, dtype=int)
    vals[inside] = grid[my[inside], mx[inside]]
    out = np.where(vals < 0, cfg.unknown_value, vals / 100.0).astype(np.float32)
    margin = np.minimum(np.abs(fx - np.round(fx)), np.abs(fy - np.round(fy)))
    return out, margin


@settings(max_examples=40, deadline=None)
@given(
    x=st.floats(-1.0, 6.0),
    y=st.floats(-1.0, 6.0),
    yaw=st.floats(-4.0, 4.0),
    seed=st.integers(0, 2**16),
)
def test_egocentric_map_matches_a_per_pixel_reference(x, y, yaw, seed):
    rng = np.random.default_rng(seed)
    grid = rng.integers(-1, 101, size=(50, 70)).astype(np.int8)
    cfg = ObservationConfig(footprint_value=0.0, unknown_value=0.3)
    origin = (-0.7, 0.4)
    image = egocentric_map(grid, 0.1, origin, (x, y, yaw), cfg)
    ref, margin = _reference_map(grid, 0.1, origin, (x, y, yaw), cfg)
    # cv2 computes coordinates in 1/1024 pixel fixed point: skip pixels on a cell boundary
    clear = margin > 0.01
    np.testing.assert_array_equal(image[clear], ref[clear])


# --------------------------------------------------------------------------- values


def test_cost_normalisation_unknown_and_outside():
    grid = np.full((10, 10), -1, dtype=np.int8)
    grid[5, 5] = 0
    grid[5, 6] = 40
    grid[5, 7] = 99
    cfg = ObservationConfig(unknown_value=0.7, footprint_value=0.0)
    # robot at the centre of cell (5, 5)
    image = egocentric_map(grid, 0.1, (0.0, 0.0), (0.55, 0.55, 0.0), cfg)
    assert image[30, 30] == 0.0
    assert image[29, 30] == pytest.approx(0.4)
    assert image[28, 30] == pytest.approx(0.99)
    assert image[30, 31] == pytest.approx(0.7)  # unknown cell
    assert image[0, 0] == pytest.approx(0.7)  # outside the grid
    assert image.min() >= 0.0 and image.max() <= 1.0


def test_default_unknown_is_free():
    grid = np.full((10, 10), -1, dtype=np.int8)
    image = egocentric_map(grid, 0.1, (0.0, 0.0), (0.55, 0.55, 0.0), NO_FOOTPRINT)
    assert image.max() == 0.0


# --------------------------------------------------------------------------- footprint


def test_round_footprint_is_drawn_at_the_centre():
    image = egocentric_map(empty_grid(), 0.1, (0.0, 0.0), (*ROBOT, 0.3))
    # pixel centres within 0.2 m of the robot: i^2 + j^2 <= 4 -> 13 pixels
    drawn = np.argwhere(image == 0.5)
    assert len(drawn) == 13
    assert {tuple(p) for p in drawn} >= {(30, 30), (28, 30), (32, 30), (30, 28), (30, 32)}
    assert image[27, 30] == 0.0 and image[29, 29] == 0.5 and image[28, 29] == 0.0
    assert np.count_nonzero(image) == 13


def test_footprint_keeps_a_lethal_cell_under_the_robot():
    grid = empty_grid()
    grid[50, 51] = 100  # 0.1 m ahead: inside the footprint
    grid[50, 50] = 20
    image = egocentric_map(grid, 0.1, (0.0, 0.0), (*ROBOT, 0.0))
    assert image[29, 30] == 1.0
    assert image[30, 30] == 0.5


def test_polygon_footprint():
    cfg = ObservationConfig(footprint=[[0.25, 0.15], [0.25, -0.15], [-0.15, -0.15], [-0.15, 0.15]])
    mask = footprint_mask(cfg)
    # pixel centres x in {0.2, 0.1, 0, -0.1} (rows 28..31), y in {0.1, 0, -0.1} (cols 29..31)
    expected = np.zeros((60, 60), dtype=bool)
    expected[28:32, 29:32] = True
    np.testing.assert_array_equal(mask, expected)


# --------------------------------------------------------------------------- local goal


def test_local_goal_on_a_straight_path():
    path = np.stack([np.arange(0.0, 10.01, 0.5), np.zeros(21)], axis=1)
    gx, gy = local_goal(path, (1.0, 0.3, 0.0), 2.0)
    assert (gx, gy) == pytest.approx((2.0, -0.3))


def test_local_goal_is_interpolated_between_sparse_poses():
    path = np.array([[0.0, 0.0], [10.0, 0.0]])
    assert local_goal(path, (1.0, 0.0, 0.0), 2.5) == pytest.approx((2.5, 0.0))


def test_local_goal_on_an_l_shaped_path():
    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 5.0]])
    # projection (0.5, 0); 0.5 m to the corner, then 1.5 m up: (1.0, 1.5)
    assert local_goal(path, (0.5, 0.1, 0.0), 2.0) == pytest.approx((0.5, 1.4))
    # same point seen by a robot facing +y: ahead 1.4, right 0.5
    assert local_goal(path, (0.5, 0.1, math.pi / 2), 2.0) == pytest.approx((1.4, -0.5))


def test_local_goal_prunes_poses_behind_the_robot():
    path = np.stack([np.linspace(-3.0, 5.0, 81), np.zeros(81)], axis=1)
    assert local_goal(path, (0.0, 0.0, 0.0), 2.0) == pytest.approx((2.0, 0.0))
    # facing backwards, the goal along the path is behind the robot
    gx, gy = local_goal(path, (0.0, 0.0, math.pi), 2.0)
    assert (gx, gy) == pytest.approx((-2.0, 0.0), abs=1e-9)


def test_local_goal_short_path_gives_its_end():
    path = np.array([[0.0, 0.0], [0.5, 0.0], [0.5, 0.5]])
    assert local_goal(path, (0.0, 0.0, 0.0), 2.0) == pytest.approx((0.5, 0.5))
    assert local_goal(np.array([[3.0, 4.0]]), (1.0, 1.0, 0.0), 2.0) == pytest.approx((2.0, 3.0))


def _wall_and_u_path():
    """A thin wall (cells x 5.5-5.6 m, y 4.0-5.8 m) right of the robot at (5.05, 5.05), and a
    plan that goes up past its end and comes back down behind it."""
    grid = empty_grid()
    grid[40:58, 55] = 100
    path = np.array([[5.05, 5.05], [5.05, 6.2], [6.0, 6.2], [6.0, 5.05]])
    return grid, path


@pytest.mark.parametrize("visible", [False, True])
def test_visible_local_goal_is_pulled_back_to_the_last_point_in_sight(visible):
    grid, path = _wall_and_u_path()
    builder = ObservationBuilder(ObservationConfig(visible_local_goal=visible))
    obs = builder.build(grid, 0.1, (0.0, 0.0), (5.05, 5.05, 0.0), path, (0.0, 0.0))
    gx, gy = (float(v) for v in obs.vector[:2])
    if not visible:
        # 2 m of arc: 1.15 m up, 0.85 m right, i.e. (5.9, 6.2): the wall is in between.
        assert (gx, gy) == pytest.approx((0.85, 1.15))
        return
    # Still on the path's top leg, past the wall's face (x 5.5), but short of where the line
    # to it would cut the wall: it clears the wall's top end (5.5, 5.8) for goals up to
    # x = 5.74; lines are sampled every half cell, so a sliver of a corner may be cut.
    assert gy == pytest.approx(1.15)
    assert 0.45 < gx < 0.72
    y_at_wall_face = 5.05 + gy * 0.45 / gx
    assert y_at_wall_face >= 5.8 - 0.02


def test_visible_local_goal_keeps_a_goal_in_sight_and_a_wholly_hidden_path():
    grid, path = _wall_and_u_path()
    cfg = ObservationConfig(visible_local_goal=True)
    # Facing the open side, the same path with nothing in the way: the arc's own goal.
    open_grid = empty_grid()
    obs = ObservationBuilder(cfg).build(open_grid, 0.1, (0, 0), (5.05, 5.05, 0.0), path, (0, 0))
    assert tuple(obs.vector[:2]) == pytest.approx((0.85, 1.15))
    # A path whose first point is already hidden behind the wall: no better goal exists,
    # the arc's goal stays.
    hidden = np.array([[6.0, 5.05], [7.0, 5.05]])
    obs = ObservationBuilder(cfg).build(grid, 0.1, (0, 0), (5.05, 5.05, 0.0), hidden, (0, 0))
    assert tuple(obs.vector[:2]) == pytest.approx((1.95, 0.0))


def test_visible_local_goal_must_be_a_bool():
    with pytest.raises(ObservationError, match="visible_local_goal"):
        ObservationConfig(visible_local_goal="yes")


# --------------------------------------------------------------------------- builder


def _grid_with(mx: int) -> np.ndarray:
    grid = empty_grid()
    grid[50, mx] = 100
    return grid


def _build(builder, grid, velocity=(0.2, -0.3)):
    path = np.array([[5.05, 5.05], [9.05, 5.05]])
    return builder.build(grid, 0.1, (0.0, 0.0), (*ROBOT, 0.0), path, velocity)


def test_builder_output_and_vector():
    obs = _build(ObservationBuilder(), _grid_with(60))
    assert isinstance(obs, Observation)
    assert obs.maps.shape == (3, 60, 60) and obs.maps.dtype == np.float32
    assert obs.vector.dtype == np.float32
    np.testing.assert_allclose(obs.vector, [2.0, 0.0, 0.2, -0.3], atol=1e-6)
    assert obs.goal == pytest.approx((2.0, 0.0))


def test_history_is_oldest_first_and_reset_refills():
    builder = ObservationBuilder()
    first = _build(builder, _grid_with(60))  # obstacle in row 20
    for k in range(3):
        assert first.maps[k, 20, 30] == 1.0
    second = _build(builder, _grid_with(61))  # row 19
    assert second.maps[0, 20, 30] == 1.0 and second.maps[1, 20, 30] == 1.0
    assert second.maps[2, 19, 30] == 1.0 and second.maps[2, 20, 30] == 0.0
    third = _build(builder, _grid_with(62))  # row 18
    fourth = _build(builder, _grid_with(63))  # row 17
    assert [int(np.argmax(third.maps[k, :, 30] == 1.0)) for k in range(3)] == [20, 19, 18]
    assert [int(np.argmax(fourth.maps[k, :, 30] == 1.0)) for k in range(3)] == [19, 18, 17]
    assert first.maps[2, 20, 30] == 1.0  # earlier outputs are not overwritten
    builder.reset()
    assert builder.frames_seen == 0
    after = _build(builder, _grid_with(65))  # row 15
    for k in range(3):
        assert after.maps[k, 15, 30] == 1.0 and after.maps[k, 17, 30] == 0.0


def test_rejected_input_leaves_history_alone():
    builder = ObservationBuilder()
    _build(builder, _grid_with(60))
    with pytest.raises(ObservationError):
        _build(builder, _grid_with(61), velocity=(float("nan"), 0.0))
    obs = _build(builder, _grid_with(62))
    assert [int(np.argmax(obs.maps[k, :, 30] == 1.0)) for k in range(3)] == [20, 20, 18]


@pytest.mark.parametrize(
    "field, kwargs, match",
    [
        ("pose", {"robot_pose": (float("nan"), 5.0, 0.0)}, "robot_pose must be finite"),
        ("pose", {"robot_pose": (5.0, 5.0)}, r"robot_pose must have shape \(3,\)"),
        ("velocity", {"velocity": (0.1, float("inf"))}, "velocity must be finite"),
        ("origin", {"origin_xy": (0.0, float("-inf"))}, "origin must be finite"),
        ("resolution", {"resolution": 0.0}, "resolution must be > 0"),
        ("resolution", {"resolution": float("nan")}, "resolution must be finite"),
        ("path", {"path": np.zeros((0, 2))}, "path is empty"),
        ("path", {"path": np.array([[0.0, float("nan")]])}, "path must be finite"),
        ("path", {"path": np.zeros(4)}, r"path must be an \(N, 2\) array"),
        ("grid", {"grid": np.zeros(3600, dtype=np.int8)}, "grid must be a 2-D"),
        ("grid", {"grid": np.full((5, 5), 101, dtype=np.int16)}, "grid values must be in -1..100"),
        ("grid", {"grid": np.zeros((5, 5), dtype=np.float32)}, "integer cost values"),
    ],
)
def test_invalid_inputs_raise_observation_error(field, kwargs, match):
    args = {
        "grid": empty_grid(),
        "resolution": 0.1,
        "origin_xy": (0.0, 0.0),
        "robot_pose": (*ROBOT, 0.0),
        "path": np.array([[5.0, 5.0], [6.0, 5.0]]),
        "velocity": (0.0, 0.0),
    }
    args.update(kwargs)
    with pytest.raises(ObservationError, match=match):
        ObservationBuilder().build(**args)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"size": 0}, "size must be >= 8"),
        ({"history": 0}, "history must be >= 1"),
        ({"resolution": -0.1}, "resolution must be > 0"),
        ({"lookahead": float("nan")}, "lookahead must be finite"),
        ({"footprint_value": 1.5}, r"footprint_value must be in \[0, 1\]"),
        ({"unknown_value": -0.1}, r"unknown_value must be in \[0, 1\]"),
        ({"footprint": [[0.0, 0.0], [1.0, 0.0]]}, "at least 3"),
        ({"progress_horizon": -1}, r"progress_horizon must be >= 0 \(0: off\)"),
        ({"progress_horizon": 2.5}, "progress_horizon must be an integer"),
        ({"progress_horizon": True}, "progress_horizon must be an integer"),
        ({"progress_step": 0.0}, "progress_step must be > 0"),
    ],
)
def test_config_validation(kwargs, match):
    with pytest.raises(ObservationError, match=match):
        ObservationConfig(**kwargs)


def test_config_dict_round_trip_and_unknown_key():
    cfg = ObservationConfig(lookahead=2.5, footprint=[[0.2, 0.1], [0.2, -0.1], [-0.2, 0.0]])
    assert ObservationConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ObservationError, match=r"^observation\.lookahed: unknown key"):
        ObservationConfig.from_dict({"lookahed": 2.0})


def test_observation_to_image():
    obs = _build(ObservationBuilder(), _grid_with(60))
    image = observation_to_image(obs)
    assert image.dtype == np.uint8 and image.shape == (60, 180)
    for k in range(3):
        assert image[20, 30 + 60 * k] == 255
        assert image[30, 30 + 60 * k] == 128  # footprint 0.5
    assert image[0, 0] == 0


def test_builder_sees_a_path_changed_in_place():
    # The builder reuses a path's checks and geometry while its contents repeat; an array the
    # caller edits in place is a new path.
    builder = ObservationBuilder(ObservationConfig())
    grid = np.zeros((60, 60), dtype=np.int8)
    pose = (0.3, -0.2, 0.4)
    path = np.array([[0.0, 0.0], [1.0, 0.5], [2.0, 2.0], [4.0, 2.5]])
    first = builder.build(grid, 0.1, (-3.0, -3.0), pose, path, (0.0, 0.0))
    np.testing.assert_array_equal(first.vector[:2], np.float32(local_goal(path, pose, 2.0)))
    path[1:] += 1.0
    second = builder.build(grid, 0.1, (-3.0, -3.0), pose, path, (0.0, 0.0))
    np.testing.assert_array_equal(second.vector[:2], np.float32(local_goal(path, pose, 2.0)))
    assert second.goal != first.goal
    with pytest.raises(ObservationError):
        path[2, 0] = np.nan
        builder.build(grid, 0.1, (-3.0, -3.0), pose, path, (0.0, 0.0))


# --------------------------------------------------------------------------- time since progress


def _build_at(builder, x, path=None, velocity=(0.0, 0.0)):
    path = np.array([[1.05, 5.05], [9.05, 5.05]]) if path is None else path
    return builder.build(empty_grid(), 0.1, (0.0, 0.0), (x, 5.05, 0.0), path, velocity)


def test_time_since_progress_counts_periods_without_progress():
    builder = ObservationBuilder(ObservationConfig(progress_horizon=4, progress_step=0.1))
    # The first build of a goal: no time has passed.
    assert _build_at(builder, 5.05).vector.tolist()[4] == 0.0
    # Standing still: one period more each build, capped at the horizon.
    seen = [float(_build_at(builder, 5.05).vector[4]) for _ in range(5)]
    assert seen == [0.25, 0.5, 0.75, 1.0, 1.0]
    assert builder.periods_since_progress == 5
    # 0.05 m on is not progress; 0.12 m on (0.17 m below the least) is.
    assert float(_build_at(builder, 5.10).vector[4]) == 1.0
    assert float(_build_at(builder, 5.22).vector[4]) == 0.0
    # Backing off counts on; coming back to where it was is no progress either.
    assert float(_build_at(builder, 4.50).vector[4]) == 0.25
    assert float(_build_at(builder, 5.22).vector[4]) == 0.5
    builder.reset()
    assert float(_build_at(builder, 4.50).vector[4]) == 0.0


def test_time_since_progress_follows_the_path_not_the_straight_line():
    # A U-shaped plan: driving its first leg takes the robot away from the goal, and is
    # progress; the straight-line distance to the goal would say it is not.
    u_path = np.array([[5.05, 5.05], [8.05, 5.05], [8.05, 6.05], [5.05, 6.05]])
    builder = ObservationBuilder(ObservationConfig(progress_horizon=10))
    for x in (5.05, 5.55, 6.05, 6.55):
        assert float(_build_at(builder, x, path=u_path).vector[4]) == 0.0


def test_time_since_progress_is_off_by_default_and_rejected_input_does_not_count():
    assert ObservationConfig().vector_dim == 4
    assert _build_at(ObservationBuilder(), 5.05).vector.shape == (4,)
    cfg = ObservationConfig(progress_horizon=2)
    assert cfg.vector_dim == 5
    builder = ObservationBuilder(cfg)
    _build_at(builder, 5.05)
    with pytest.raises(ObservationError):
        _build_at(builder, 5.05, velocity=(float("nan"), 0.0))
    assert builder.periods_since_progress == 0
    assert float(_build_at(builder, 5.05).vector[4]) == 0.5
