"""Tests for the A* global planner on small hand-made OccupancyGrids."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drl_local_planner.global_planner import PlanningError, astar, path_length, plan_path

RES = 0.1
ORIGIN = (0.0, 0.0)


def empty_map(h: int = 100, w: int = 100) -> np.ndarray:
    return np.zeros((h, w), dtype=np.int8)


def wall_map() -> np.ndarray:
    """10 x 10 m; a wall at x = 5.0..5.2 m from y = 0 to 8 m, open above."""
    grid = empty_map()
    grid[0:80, 50:52] = 100
    return grid


def min_clearance(grid: np.ndarray, path: np.ndarray, res: float = RES) -> float:
    """Smallest distance (m) from a path point to an obstacle cell centre, brute force."""
    ys, xs = np.nonzero(grid >= 65)
    centres = np.stack([(xs + 0.5) * res, (ys + 0.5) * res], axis=1)
    d = np.hypot(path[:, None, 0] - centres[None, :, 0], path[:, None, 1] - centres[None, :, 1])
    return float(d.min())


def test_path_goes_around_a_wall():
    grid = wall_map()
    path = plan_path(grid, RES, ORIGIN, (2.0, 2.0), (8.0, 2.0), robot_radius=0.2)
    assert path.shape[1] == 2
    assert path[0] == pytest.approx((2.0, 2.0))
    assert path[-1] == pytest.approx((8.0, 2.0))
    assert path[:, 1].max() > 8.0  # went over the top of the wall
    # Around the wall end at (5.1, 8.0): at least 2 * hypot(3, 6) = 13.4 m; not a wild detour.
    length = path_length(path)
    assert 13.4 < length < 16.0
    # Unsimplified: neighbouring cells, at most one diagonal step apart.
    steps = np.hypot(*np.diff(path[1:-1], axis=0).T)
    assert steps.max() <= math.sqrt(2) * RES + 1e-9


def test_path_avoids_inflated_obstacles():
    grid = wall_map()
    radius = 0.3
    path = plan_path(grid, RES, ORIGIN, (2.0, 2.0), (8.0, 2.0), robot_radius=radius)
    assert min_clearance(grid, path) > radius


def test_clearance_cost_keeps_path_off_walls():
    grid = empty_map()
    grid[45:55, 45:55] = 100  # a pillar on the straight line
    start, goal = (1.0, 5.05), (9.0, 5.05)
    hugging = plan_path(grid, RES, ORIGIN, start, goal, 0.2, clearance_weight=0.0)
    pushed = plan_path(grid, RES, ORIGIN, start, goal, 0.2)
    assert min_clearance(grid, pushed) > min_clearance(grid, hugging)
    assert min_clearance(grid, pushed) >= 0.35  # soft push: 0.2 m radius + a margin


def test_open_map_path_is_near_straight():
    grid = empty_map()
    start, goal = (1.05, 1.05), (8.05, 4.05)
    straight = math.hypot(7.0, 3.0)
    path = plan_path(grid, RES, ORIGIN, start, goal, 0.2)
    # An 8-connected path is at most 8.2 % longer than the straight line (octile vs L2).
    assert straight <= path_length(path) <= 1.083 * straight
    smooth = plan_path(grid, RES, ORIGIN, start, goal, 0.2, simplify=True)
    assert path_length(smooth) == pytest.approx(straight, rel=0.01)
    assert len(smooth) < len(path) / 5


def test_narrow_gap_found_even_when_coarse_grid_blocks_it():
    grid = empty_map(200, 200)  # 0.05 m cells, 10 x 10 m
    grid[:, 100:102] = 100
    grid[96:105, 100:102] = 0  # 9 free cells: one cell column is > 0.2 m from both sides
    start, goal = (2.0, 2.0), (8.0, 8.0)
    fast = plan_path(grid, 0.05, ORIGIN, start, goal, robot_radius=0.2)
    full = plan_path(grid, 0.05, ORIGIN, start, goal, robot_radius=0.2, coarse_factor=1)
    for path in (fast, full):
        crossing = path[np.argmin(np.abs(path[:, 0] - 5.05))]
        assert crossing[1] == pytest.approx(5.025)
        assert min_clearance(grid, path, 0.05) > 0.2
    assert path_length(fast) == pytest.approx(path_length(full), rel=0.02)


def test_bool_grid_and_origin_offset():
    obstacles = wall_map() >= 65
    origin = (-3.0, 2.0)
    path = plan_path(obstacles, RES, origin, (-1.0, 4.0), (5.0, 4.0), 0.2)
    assert path[:, 1].max() > 10.0  # wall top at y = 2 + 8 m
    assert path[-1] == pytest.approx((5.0, 4.0))


def test_unknown_cells_follow_allow_unknown():
    grid = wall_map()
    grid[80:100, 50:52] = -1  # the way over the wall is unknown
    path = plan_path(grid, RES, ORIGIN, (2.0, 2.0), (8.0, 2.0), 0.2, allow_unknown=True)
    assert path_length(path) > 13.4
    with pytest.raises(PlanningError, match="no path from start"):
        plan_path(grid, RES, ORIGIN, (2.0, 2.0), (8.0, 2.0), 0.2, allow_unknown=False)


def test_start_and_goal_in_the_same_cell():
    path = plan_path(empty_map(), RES, ORIGIN, (2.01, 2.01), (2.04, 2.06), 0.2)
    assert path.tolist() == [[2.01, 2.01], [2.04, 2.06]]


@pytest.mark.parametrize(
    ("goal", "message"),
    [
        ((12.0, 2.0), r"goal \(12\.00, 2\.00\) is outside the map"),
        ((-0.01, 2.0), r"goal \(-0\.01, 2\.00\) is outside the map"),
        (
            (5.1, 2.0),
            r"goal \(5\.10, 2\.00\) is inside an obstacle \(inflated by robot radius 0\.20\)",
        ),
        ((4.85, 2.0), r"goal \(4\.85, 2\.00\) is inside an obstacle"),  # 0.2 m from the wall
    ],
)
def test_goal_failures(goal, message):
    with pytest.raises(PlanningError, match=message):
        plan_path(wall_map(), RES, ORIGIN, (2.0, 2.0), goal, 0.2)


def test_start_failures():
    with pytest.raises(PlanningError, match=r"start \(5\.10, 2\.00\) is inside an obstacle"):
        plan_path(wall_map(), RES, ORIGIN, (5.1, 2.0), (8.0, 2.0), 0.2)
    with pytest.raises(PlanningError, match=r"start \(2\.00, -1\.00\) is outside the map"):
        plan_path(wall_map(), RES, ORIGIN, (2.0, -1.0), (8.0, 2.0), 0.2)


def test_no_path():
    grid = empty_map()
    grid[:, 50:52] = 100
    with pytest.raises(PlanningError, match=r"no path from start \(2\.00, 2\.00\) to goal"):
        plan_path(grid, RES, ORIGIN, (2.0, 2.0), (8.0, 2.0), 0.2)


def test_bad_inputs():
    with pytest.raises(PlanningError, match="resolution"):
        plan_path(empty_map(), 0.0, ORIGIN, (1.0, 1.0), (2.0, 2.0), 0.2)
    with pytest.raises(PlanningError, match="finite"):
        plan_path(empty_map(), RES, ORIGIN, (math.nan, 1.0), (2.0, 2.0), 0.2)
    with pytest.raises(PlanningError, match="2-D"):
        plan_path(np.zeros(10, dtype=np.int8), RES, ORIGIN, (0.1, 0.0), (0.5, 0.0), 0.2)


def test_path_length():
    assert path_length(np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 5.0]])) == pytest.approx(6.0)
    assert path_length(np.zeros((1, 2))) == 0.0
    assert path_length(np.zeros((0, 2))) == 0.0


@settings(max_examples=25, deadline=None)
@given(
    st.floats(0.5, 9.5),
    st.floats(0.5, 9.5),
    st.floats(0.5, 9.5),
    st.floats(0.5, 9.5),
)
def test_property_open_map_bounds(sx, sy, gx, gy):
    path = plan_path(empty_map(), RES, ORIGIN, (sx, sy), (gx, gy), 0.2)
    straight = math.hypot(gx - sx, gy - sy)
    # Cell-centre detours add at most a cell diagonal at each end.
    slack = 2 * math.sqrt(2) * RES
    assert straight - 1e-9 <= path_length(path) <= 1.083 * straight + slack


@pytest.mark.parametrize("seed", range(12))
def test_corridor_search_equals_search_on_the_masked_grid(seed):
    # The corridor search runs on the corridor's bounding box only; path and tie-breaks must
    # be those of the same search over the whole grid with the outside blocked.
    rng = np.random.default_rng(seed)
    h, w = rng.integers(20, 60, 2)
    blocked = rng.random((h, w)) < 0.2
    factor = 1.0 + rng.choice([0.0, 0.5, 3.0], size=(h, w))
    allowed = np.zeros((h, w), dtype=bool)
    r0, c0 = rng.integers(0, h // 2), rng.integers(0, w // 2)
    allowed[r0 : r0 + rng.integers(5, h), c0 : c0 + rng.integers(5, w)] = True
    allowed &= rng.random((h, w)) < 0.9
    free = np.argwhere(allowed & ~blocked)
    for _ in range(5):
        (sy, sx), (gy, gx) = free[rng.integers(len(free), size=2)]
        ours = astar(blocked, factor, (int(sx), int(sy)), (int(gx), int(gy)), allowed=allowed)
        ref = astar(blocked | ~allowed, factor, (int(sx), int(sy)), (int(gx), int(gy)))
        if ref is None:
            assert ours is None
        else:
            np.testing.assert_array_equal(ours, ref)
    outside = np.argwhere(~allowed)
    if len(outside):
        (oy, ox) = outside[0]
        assert astar(blocked, factor, (int(ox), int(oy)), (int(gx), int(gy)), allowed) is None


@pytest.mark.parametrize("far", [1e308, -1e308])
def test_finite_but_huge_coordinates_are_off_the_map_not_an_overflow(far):
    """Found by tests/test_fuzz.py (make_plan with a start at 1e308 m): the cell index
    overflowed to infinity and math.floor raised OverflowError out of the service."""
    from drl_local_planner.planner import nearest_free_point

    grid = np.zeros((20, 20), dtype=np.int8)
    with pytest.raises(PlanningError, match=r"goal .* is outside the map"):
        plan_path(grid, 0.05, (0.0, 0.0), (0.5, 0.5), (far, 0.5), 0.1)
    with pytest.raises(PlanningError, match=r"start .* is outside the map"):
        plan_path(grid, 0.05, (0.0, 0.0), (0.5, far), (0.5, 0.5), 0.1)
    assert nearest_free_point(grid, 0.05, (0.0, 0.0), (far, 0.5), 0.1) is None
