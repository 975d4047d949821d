"""Unit and property tests for the costmap_2d-compatible local costmap."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drl_local_planner import costmap as costmap_module
from drl_local_planner.costmap import (
    FREE_SPACE,
    INSCRIBED,
    LETHAL,
    NO_INFORMATION,
    CostmapConfig,
    CostmapError,
    LocalCostmap,
    ScanInput,
    cost_to_occupancy,
    grid_update_region,
    inflation_cost,
    occupancy_to_cost,
)

# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------


def one_beam(r: float, angle: float = 0.0, range_min: float = 0.05, range_max: float = 10.0):
    return ScanInput(angle, 0.01, range_min, range_max, np.array([r], dtype=np.float32))


def centred_costmap(**kwargs) -> LocalCostmap:
    """6 x 6 m at 0.1 m; origin (-3, -3), so world (0.05, 0.05) is the centre of cell (30, 30)."""
    cm = LocalCostmap(CostmapConfig(**kwargs))
    assert cm.origin == pytest.approx((-3.0, -3.0))
    return cm


def cost_at(cm: LocalCostmap, x: float, y: float, grid=None) -> int:
    cell = cm.world_to_map(x, y)
    assert cell is not None
    g = cm.obstacles if grid is None else grid
    return int(g[cell[1], cell[0]])


SENSOR = (0.05, 0.05, 0.0)  # centre of cell (30, 30), facing +x


# ---------------------------------------------------------------------------------------------
# value table
# ---------------------------------------------------------------------------------------------


def test_cost_to_occupancy_boundaries():
    costs = np.array([0, 1, 2, 3, 4, 252, 253, 254, 255], dtype=np.uint8)
    # 1 + 97 * (c - 1) // 251: c = 3 -> 1 + 194 // 251 = 1; c = 4 -> 1 + 291 // 251 = 2;
    # c = 252 -> 1 + 97 = 98.
    expected = [0, 1, 1, 1, 2, 98, 99, 100, -1]
    out = cost_to_occupancy(costs)
    assert out.dtype == np.int8
    assert out.tolist() == expected


def test_occupancy_to_cost_boundaries():
    values = np.array([-1, 0, 1, 2, 97, 98, 99, 100], dtype=np.int8)
    # smallest c with 1 + 97 (c - 1) // 251 == v: v = 2 -> c = 4; v = 97 -> 97 (c - 1) >= 96 * 251
    # -> c = 250; v = 98 -> c = 252.
    expected = [255, 0, 1, 4, 250, 252, 253, 254]
    out = occupancy_to_cost(values)
    assert out.dtype == np.uint8
    assert out.tolist() == expected


def test_value_table_full_round_trip():
    values = np.arange(-1, 101, dtype=np.int8)
    assert cost_to_occupancy(occupancy_to_cost(values)).tolist() == values.tolist()
    costs = np.arange(256, dtype=np.uint8)
    back = occupancy_to_cost(cost_to_occupancy(costs))
    # Reading back gives the smallest cost in the same published bucket.
    assert (back <= costs).all()
    assert (cost_to_occupancy(back) == cost_to_occupancy(costs)).all()


@pytest.mark.parametrize("bad", [101, -2, 127, -128])
def test_occupancy_to_cost_rejects_out_of_range(bad):
    with pytest.raises(ValueError, match=f"occupancy value {bad} is outside"):
        occupancy_to_cost(np.array([0, bad, 5], dtype=np.int16))


def test_value_table_keeps_shape():
    grid = np.array([[0, 254], [253, 255]], dtype=np.uint8)
    assert cost_to_occupancy(grid).tolist() == [[0, 100], [99, -1]]


@given(st.lists(st.integers(-1, 100), min_size=1, max_size=50))
def test_property_occupancy_round_trip(values):
    v = np.array(values, dtype=np.int8)
    assert (cost_to_occupancy(occupancy_to_cost(v)) == v).all()


# ---------------------------------------------------------------------------------------------
# inflation
# ---------------------------------------------------------------------------------------------


def test_inflation_single_lethal_cell_hand_computed():
    cm = centred_costmap()
    assert cm.mark_points([[0.55, 0.05]]) == 1  # cell (35, 30)
    costs = cm.compute_costs()
    lx, ly = 35, 30

    def c(dx, dy):
        return int(costs[ly + dy, lx + dx])

    assert c(0, 0) == LETHAL  # d = 0
    assert c(1, 0) == INSCRIBED  # d = 0.1
    assert c(2, 0) == INSCRIBED  # d = 0.2 = inscribed radius
    assert c(1, 1) == INSCRIBED  # d = 0.1414
    assert c(2, 1) == 199  # d = 0.2236: 252 exp(-0.2361) = 199.01
    assert c(3, 0) == 92  # d = 0.3: 252 exp(-1) = 92.71
    assert c(3, 1) == 78  # d = 0.3162: 252 exp(-1.162) = 78.82
    assert c(-4, 0) == 34  # d = 0.4: 252 exp(-2) = 34.10
    assert c(0, -5) == 12  # d = 0.5: 252 exp(-3) = 12.55
    assert c(5, 1) == 11  # d = 0.5099: 11.36
    assert c(5, 2) == 8  # d = 0.5385: 8.54
    assert c(3, 4) == 12  # d = 0.5 again, diagonal
    assert c(6, 0) == FREE_SPACE  # d = 0.6 > 0.55
    assert c(4, 4) == FREE_SPACE  # d = 0.5657 > 0.55
    assert c(5, 3) == FREE_SPACE  # d = 0.5831


def test_inflation_cost_function():
    assert inflation_cost(0.0, 0.2, 0.55, 10.0) == LETHAL
    assert inflation_cost(0.2, 0.2, 0.55, 10.0) == INSCRIBED
    assert inflation_cost(0.3, 0.2, 0.55, 10.0) == 92
    assert inflation_cost(0.55, 0.2, 0.55, 10.0) == int(252 * math.exp(-3.5))
    assert inflation_cost(0.56, 0.2, 0.55, 10.0) == FREE_SPACE


@given(
    st.floats(0.0, 1.0),
    st.floats(0.0, 1.0),
    st.floats(0.0, 0.5),
    st.floats(0.0, 1.0),
    st.floats(0.0, 30.0),
)
def test_property_inflation_monotone_in_distance(d1, d2, inscribed, inflation, scale):
    near, far = min(d1, d2), max(d1, d2)
    assert inflation_cost(near, inscribed, inflation, scale) >= inflation_cost(
        far, inscribed, inflation, scale
    )


def brute_force_costs(obstacles: np.ndarray, res, inscribed, inflation, scale) -> np.ndarray:
    """costmap_2d's inflation written the slow way: every cell against every lethal cell."""
    h, w = obstacles.shape
    out = obstacles.copy()
    sources = np.argwhere(obstacles == LETHAL)
    if len(sources) == 0:
        return out
    for my in range(h):
        for mx in range(w):
            d2 = min((sy - my) ** 2 + (sx - mx) ** 2 for sy, sx in sources)
            cost = inflation_cost(math.sqrt(d2) * res, inscribed, inflation, scale)
            old = int(obstacles[my, mx])
            if old == NO_INFORMATION:
                out[my, mx] = cost if cost >= INSCRIBED else NO_INFORMATION
            else:
                out[my, mx] = max(old, cost)
    return out


def random_obstacles(seed: int, h: int, w: int, unknown: bool) -> np.ndarray:
    rng = np.random.default_rng(seed)
    choices = [FREE_SPACE, LETHAL, NO_INFORMATION] if unknown else [FREE_SPACE, LETHAL]
    p = [0.85, 0.05, 0.10] if unknown else [0.95, 0.05]
    return rng.choice(np.array(choices, dtype=np.uint8), size=(h, w), p=p)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 14), st.integers(1, 14), st.booleans())
def test_property_distance_and_inflation_match_brute_force(seed, h, w, unknown):
    res = 0.1
    cfg = CostmapConfig(width_m=w * res, height_m=h * res, resolution=res)
    cm = LocalCostmap(cfg)
    obstacles = random_obstacles(seed, h, w, unknown)
    cm.obstacles[...] = obstacles

    dist = cm.cell_distances_to_lethal()
    sources = np.argwhere(obstacles == LETHAL)
    if len(sources):
        ys, xs = np.mgrid[0:h, 0:w]
        d2 = np.min(
            (ys[..., None] - sources[:, 0]) ** 2 + (xs[..., None] - sources[:, 1]) ** 2, axis=-1
        )
        # Integer-cell distances must match exactly: squared distance rounds to the integer.
        assert (np.rint(dist.astype(np.float64) ** 2) == d2).all()
        assert np.allclose(dist, np.sqrt(d2), atol=1e-4)
    else:
        assert np.isinf(dist).all()

    expected = brute_force_costs(obstacles, res, 0.2, 0.55, 10.0)
    assert (cm.compute_costs() == expected).all()


def test_distance_transform_exact_on_a_larger_grid():
    # 60 x 60 with sparse sources: far distances (up to ~40 cells) must still be exact.
    cfg = CostmapConfig()
    cm = LocalCostmap(cfg)
    rng = np.random.default_rng(7)
    obstacles = np.zeros((60, 60), dtype=np.uint8)
    src = rng.integers(0, 60, size=(4, 2))
    obstacles[src[:, 0], src[:, 1]] = LETHAL
    cm.obstacles[...] = obstacles
    ys, xs = np.mgrid[0:60, 0:60]
    d2 = np.min((ys[..., None] - src[:, 0]) ** 2 + (xs[..., None] - src[:, 1]) ** 2, axis=-1)
    dist = cm.cell_distances_to_lethal().astype(np.float64)
    assert (np.rint(dist**2) == d2).all()


def test_inflation_never_lowers_and_keeps_unknown_beyond_inscribed():
    cm = centred_costmap(track_unknown_space=True)
    assert (cm.obstacles == NO_INFORMATION).all()
    cm.mark_points([[0.05, 0.05]])
    costs = cm.compute_costs()
    assert costs[30, 30] == LETHAL
    assert costs[30, 32] == INSCRIBED  # unknown -> inscribed (cost >= INSCRIBED)
    assert costs[30, 33] == NO_INFORMATION  # 92 would be lower: unknown stays unknown
    assert costs[30, 40] == NO_INFORMATION
    assert cm.occupancy()[30, 30] == 100
    assert cm.occupancy()[30, 40] == -1


def test_footprint_inscribed_radius_drives_inflation():
    square = [[0.3, 0.3], [-0.3, 0.3], [-0.3, -0.3], [0.3, -0.3]]
    cfg = CostmapConfig(footprint=square, robot_radius=0.05)
    assert cfg.inscribed_radius == pytest.approx(0.3)
    assert cfg.circumscribed_radius == pytest.approx(math.sqrt(0.18))
    cm = LocalCostmap(cfg)
    cm.mark_points([[0.05, 0.05]])
    costs = cm.compute_costs()
    assert costs[30, 33] == INSCRIBED  # d = 0.3 = inscribed
    assert costs[30, 34] == int(252 * math.exp(-10 * 0.1))  # d = 0.4


# ---------------------------------------------------------------------------------------------
# obstacle layer: marking and ray clearing
# ---------------------------------------------------------------------------------------------


def test_hit_is_marked_and_ray_cleared():
    cm = centred_costmap()
    cm.obstacles[30, 31:40] = LETHAL  # stale obstacles along the ray
    cm.mark_and_clear(one_beam(1.0), SENSOR)
    assert cost_at(cm, 1.05, 0.05) == LETHAL  # the hit cell (40, 30)
    assert (cm.obstacles[30, 30:40] == FREE_SPACE).all()


def test_ray_clearing_removes_obstacle_that_moved_away():
    cm = centred_costmap()
    cm.mark_and_clear(one_beam(1.0), SENSOR)
    cm.compute_costs()
    assert cost_at(cm, 1.05, 0.05) == LETHAL
    cm.mark_and_clear(one_beam(2.0), SENSOR)  # the obstacle is now 2 m away
    costs = cm.compute_costs()
    assert cost_at(cm, 1.05, 0.05) == FREE_SPACE
    assert cost_at(cm, 2.05, 0.05) == LETHAL
    assert cost_at(cm, 1.05, 0.05, costs) == FREE_SPACE  # inflation went with it


def test_positive_inf_clears_and_marks_nothing():
    cm = centred_costmap()
    cm.mark_points([[1.05, 0.05], [2.85, 0.05]])
    cm.compute_costs()
    cm.mark_and_clear(one_beam(math.inf), SENSOR)
    # Cleared up to raytrace_range (3 m from x = 0.05 reaches the window edge at 3.0).
    assert (cm.obstacles == FREE_SPACE).all()


def test_positive_inf_clears_only_up_to_raytrace_range():
    cm = centred_costmap(raytrace_range=1.5)
    cm.mark_points([[1.05, 0.05], [2.05, 0.05]])
    cm.compute_costs()
    cm.mark_and_clear(one_beam(math.inf), SENSOR)
    assert cost_at(cm, 1.05, 0.05) == FREE_SPACE
    assert cost_at(cm, 2.05, 0.05) == LETHAL


@pytest.mark.parametrize("bad", [math.nan, -math.inf])
def test_nan_and_negative_inf_are_ignored(bad):
    cm = centred_costmap()
    cm.mark_points([[1.05, 0.05]])
    cm.compute_costs()
    before = cm.obstacles.copy()
    cm.mark_and_clear(one_beam(bad), SENSOR)
    assert (cm.obstacles == before).all()


def test_reading_below_range_min_is_ignored():
    cm = centred_costmap()
    cm.mark_points([[1.05, 0.05]])
    cm.compute_costs()
    before = cm.obstacles.copy()
    cm.mark_and_clear(one_beam(0.03, range_min=0.1), SENSOR)
    assert (cm.obstacles == before).all()


def test_reading_above_range_max_clears_like_no_return():
    cm = centred_costmap()
    cm.mark_points([[1.05, 0.05], [2.05, 0.05]])
    cm.compute_costs()
    cm.mark_and_clear(one_beam(2.6, range_max=1.5), SENSOR)
    # Not an obstacle; cleared up to min(range_max, raytrace_range) = 1.5 m.
    assert cost_at(cm, 1.05, 0.05) == FREE_SPACE
    assert cost_at(cm, 2.05, 0.05) == LETHAL
    assert cost_at(cm, 2.65, 0.05) == FREE_SPACE


def test_return_beyond_obstacle_range_clears_but_is_not_marked():
    cm = centred_costmap(obstacle_range=2.5, raytrace_range=3.0)
    cm.mark_points([[1.05, 0.05]])
    cm.compute_costs()
    cm.mark_and_clear(one_beam(2.7), SENSOR)
    assert cost_at(cm, 1.05, 0.05) == FREE_SPACE
    assert cost_at(cm, 2.75, 0.05) == FREE_SPACE
    assert (cm.obstacles == FREE_SPACE).all()


def test_hit_outside_window_clears_to_edge():
    cm = centred_costmap(obstacle_range=5.0, raytrace_range=5.0)
    cm.mark_points([[2.95, 0.05]])  # last column
    cm.compute_costs()
    cm.mark_and_clear(one_beam(4.0), SENSOR)
    assert (cm.obstacles == FREE_SPACE).all()


def test_diagonal_ray_marks_and_clears_bresenham_cells():
    cm = centred_costmap()
    cm.obstacles[...] = LETHAL
    # 45 degrees from the centre of (30, 30): hit at (0.05 + 0.7071, 0.05 + 0.7071) -> (37, 37).
    cm.mark_and_clear(one_beam(1.0, angle=math.pi / 4), SENSOR)
    for i in range(7):
        assert cm.obstacles[30 + i, 30 + i] == FREE_SPACE
    assert cm.obstacles[37, 37] == LETHAL
    assert cm.obstacles[30, 31] == LETHAL  # off the line: untouched


def _bresenham2d(dx: int, dy: int):
    """costmap_2d's bresenham2D from (0, 0) to (dx, dy), the end cell included."""
    adx, ady = abs(dx), abs(dy)
    sx, sy = (dx > 0) - (dx < 0), (dy > 0) - (dy < 0)
    major, minor = (adx, ady) if adx >= ady else (ady, adx)
    error = major // 2
    x = y = 0
    cells = [(x, y)]
    for _ in range(major):
        error += minor
        if adx >= ady:
            x += sx
            if error >= major:
                y += sy
                error -= major
        else:
            y += sy
            if error >= major:
                x += sx
                error -= major
        cells.append((x, y))
    return cells


def test_line_table_rows_are_costmap_2d_bresenham_lines():
    reach, width = 7, 40
    table = costmap_module._line_table(reach, width)
    side = 2 * reach + 1
    for dy in range(-reach, reach + 1):
        for dx in range(-reach, reach + 1):
            row = table[(dy + reach) * side + (dx + reach)]
            expected = [y * width + x for x, y in _bresenham2d(dx, dy)]
            assert row[: len(expected)].tolist() == expected
            assert (row[len(expected) :] == 0).all()  # padding: the start cell again


@pytest.mark.parametrize("table_reach", [None, 3])
def test_rays_across_the_whole_window_clear_their_lines(table_reach):
    # raytrace_range beyond the window: lines up to the window's diagonal are looked up; a
    # table too short for a line (3: forced here) grows to fit it.
    cm = centred_costmap(raytrace_range=20.0, obstacle_range=20.0)
    if table_reach is not None:
        cm._line_reach = table_reach
    cm.obstacles[...] = LETHAL
    cm.mark_and_clear(one_beam(np.inf, angle=math.pi / 4, range_max=20.0), (-2.95, -2.95, 0.0))
    for i in range(60):
        assert cm.obstacles[i, i] == FREE_SPACE
    assert cm.obstacles[0, 1] == LETHAL


def test_inflation_beyond_the_uint8_table_matches_brute_force():
    # A 1.8 m radius at 0.1 m reaches k = 324 cells^2 > 255: the numpy lookup path.
    res = 0.1
    cm = LocalCostmap(
        CostmapConfig(width_m=2.4, height_m=2.0, resolution=res, inflation_radius=1.8)
    )
    obstacles = random_obstacles(3, 20, 24, unknown=True)
    cm.obstacles[...] = obstacles
    expected = brute_force_costs(obstacles, res, 0.2, 1.8, 10.0)
    assert (cm.compute_costs() == expected).all()


def test_scan_angles_follow_sensor_yaw():
    cm = centred_costmap()
    cm.mark_and_clear(one_beam(1.0, angle=0.0), (0.05, 0.05, math.pi / 2))
    assert cost_at(cm, 0.05, 1.05) == LETHAL


def test_two_sensors_fuse_in_one_grid():
    cm = centred_costmap()
    front = ScanInput(-0.1, 0.1, 0.05, 10.0, np.array([1.0, 1.0, 1.0], dtype=np.float32))
    # The rear sensor faces -x: its first beam hits 1.5 m behind the robot, its second beam
    # (yaw + pi) points forward with no return, straight through the front sensor's hit.
    rear = ScanInput(0.0, math.pi, 0.05, 10.0, np.array([1.5, math.inf], dtype=np.float32))
    cm.mark_and_clear(front, (0.05, 0.05, 0.0))
    cm.mark_and_clear(rear, (0.05, 0.05, math.pi))
    cm.compute_costs()
    assert cost_at(cm, 1.05, 0.05) == LETHAL  # front: not cleared by the rear's +inf beam
    assert cost_at(cm, -1.45, 0.05) == LETHAL  # rear
    # Next cycle the +inf beam does clear the front cell (the obstacle is gone).
    cm.mark_and_clear(rear, (0.05, 0.05, math.pi))
    cm.compute_costs()
    assert cost_at(cm, 1.05, 0.05) == FREE_SPACE


def test_sensor_outside_window_marks_but_does_not_clear():
    cm = centred_costmap()
    cm.obstacles[30, 0:10] = LETHAL
    cm.mark_and_clear(one_beam(2.0), (-4.0, 0.05, 0.0))  # sensor 1 m left of the window
    assert cost_at(cm, -2.0 + 0.01, 0.05) == LETHAL  # hit at x = -2.0
    assert cm.obstacles[30, 0] == LETHAL


def test_track_unknown_space_rays_clear_unknown():
    cm = centred_costmap(track_unknown_space=True)
    cm.mark_and_clear(one_beam(1.0), SENSOR)
    assert (cm.obstacles[30, 30:40] == FREE_SPACE).all()
    assert cm.obstacles[30, 40] == LETHAL
    assert cm.obstacles[30, 41] == NO_INFORMATION
    assert cm.obstacles[31, 35] == NO_INFORMATION


def test_full_360_scan_runs():
    cm = centred_costmap()
    ranges = np.full(360, 1.0, dtype=np.float32)
    ranges[::2] = np.inf
    scan = ScanInput(-math.pi, 2 * math.pi / 360, 0.05, 10.0, ranges)
    cm.update_origin(0.0, 0.0)
    cm.mark_and_clear(scan, (0.0, 0.0, 0.3))
    costs = cm.compute_costs()
    assert 55 < (costs == LETHAL).sum() <= 180  # a 1 m ring is about 63 cells round
    assert costs[30, 30] == FREE_SPACE  # well inside the 1 m ring


# ---------------------------------------------------------------------------------------------
# rolling window and coordinates
# ---------------------------------------------------------------------------------------------


def test_world_to_map_and_map_to_world():
    cm = centred_costmap()
    assert cm.world_to_map(0.05, 0.05) == (30, 30)
    assert cm.world_to_map(-3.0, -3.0) == (0, 0)
    assert cm.world_to_map(-2.999, 2.999) == (0, 59)
    assert cm.world_to_map(3.0, 0.0) is None  # the far edge belongs to the next window
    assert cm.world_to_map(-3.001, 0.0) is None
    assert cm.world_to_map_no_bounds(-3.001, 0.0) == (-1, 30)
    assert cm.map_to_world(0, 0) == pytest.approx((-2.95, -2.95))
    assert cm.map_to_world(30, 30) == pytest.approx((0.05, 0.05))
    # row-major: cell (mx, my) is costs[my, mx], flat index my * width + mx
    cm.mark_points([[-2.95 + 0.1 * 7, -2.95 + 0.1 * 3]])
    assert cm.obstacles.ravel()[3 * 60 + 7] == LETHAL


def test_update_origin_snaps_to_whole_cells():
    cm = centred_costmap()
    assert cm.update_origin(0.05, 0.09) is False  # less than a cell
    assert cm.update_origin(1.23, -0.47) is True
    # dx = trunc(12.3) = 12, dy = trunc(-4.7) = -4 (costmap_2d truncates toward zero)
    assert cm.origin == pytest.approx((-1.8, -3.4))
    assert cm.update_origin(1.23, -0.47) is False


def test_rolling_window_keeps_obstacles_in_world_coordinates():
    cm = centred_costmap()
    cm.mark_points([[1.05, 0.55], [-2.95, 0.05]])
    cm.compute_costs()
    moved = cm.update_origin(1.23, -0.47)
    assert moved
    assert cost_at(cm, 1.05, 0.55) == LETHAL
    assert cost_at(cm, 1.05, 0.55, cm.costs) == LETHAL
    assert cm.world_to_map(-2.95, 0.05) is None  # left the window
    assert int((cm.obstacles == LETHAL).sum()) == 1
    costs = cm.compute_costs()
    mx, my = cm.world_to_map(1.05, 0.55)
    assert costs[my, mx + 3] == 92  # inflation recomputed around the moved cell
    # Drive back: the obstacle that left does not come back.
    cm.update_origin(-1.0, 0.0)
    assert cost_at(cm, -2.95, 0.05) == FREE_SPACE
    assert cost_at(cm, 1.05, 0.55) == LETHAL


def test_rolling_window_new_cells_unknown_when_tracking():
    cm = centred_costmap(track_unknown_space=True)
    cm.obstacles[...] = FREE_SPACE
    cm.update_origin(1.0, 0.0)
    assert (cm.obstacles[:, -10:] == NO_INFORMATION).all()
    assert (cm.obstacles[:, :-10] == FREE_SPACE).all()


def test_long_drive_does_not_drift():
    cm = centred_costmap()
    for i in range(1, 2001):
        cm.update_origin(0.037 * i, -0.021 * i)
    ox, oy = cm.origin
    assert ox / 0.1 == pytest.approx(round(ox / 0.1), abs=1e-9)
    assert oy / 0.1 == pytest.approx(round(oy / 0.1), abs=1e-9)
    assert cm.world_to_map(0.037 * 2000, -0.021 * 2000) is not None


# ---------------------------------------------------------------------------------------------
# update region and config
# ---------------------------------------------------------------------------------------------


def test_grid_update_region():
    a = np.zeros((6, 8), dtype=np.int8)
    assert grid_update_region(a, a.copy()) is None
    b = a.copy()
    b[2, 5] = 100
    assert grid_update_region(a, b) == (5, 2, 1, 1)
    b[4, 1] = -1
    x, y, w, h = grid_update_region(a, b)
    assert (x, y, w, h) == (1, 2, 5, 3)
    patched = a.copy()
    patched[y : y + h, x : x + w] = b[y : y + h, x : x + w]
    assert (patched == b).all()
    with pytest.raises(CostmapError, match="same shape"):
        grid_update_region(a, np.zeros((6, 9), dtype=np.int8))


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"resolution": 0.0}, "resolution"),
        ({"resolution": math.nan}, "resolution"),
        ({"width_m": 6.05}, "width_m"),
        ({"height_m": -1.0}, "height_m"),
        ({"robot_radius": -0.1}, "robot_radius"),
        ({"inflation_radius": "big"}, "inflation_radius"),
        ({"cost_scaling_factor": -1.0}, "cost_scaling_factor"),
        ({"obstacle_range": 0.0}, "obstacle_range"),
        ({"raytrace_range": math.inf}, "raytrace_range"),
        ({"track_unknown_space": 1}, "track_unknown_space"),
        ({"global_frame": ""}, "global_frame"),
        ({"footprint": [[0.1, 0.1], [0.2, 0.2]]}, "footprint"),
        ({"footprint": [[0.1, 0.1, 0.0], [0.2, 0.2], [0.1, 0.0]]}, "footprint"),
    ],
)
def test_config_errors_name_the_field(kwargs, field):
    with pytest.raises(CostmapError, match=field):
        CostmapConfig(**kwargs)


def test_config_from_dict():
    cfg = CostmapConfig.from_dict({"width_m": 4.0, "height_m": 3.0, "resolution": 0.05})
    cm = LocalCostmap(cfg)
    assert (cm.width, cm.height) == (80, 60)
    assert cm.costs.shape == (60, 80)
    with pytest.raises(CostmapError, match=r"^costmap\.widht: unknown key"):
        CostmapConfig.from_dict({"widht": 4.0})


def test_scan_input_validation():
    with pytest.raises(CostmapError, match="range_max"):
        ScanInput(0.0, 0.1, 1.0, 0.5, np.ones(3))
    with pytest.raises(CostmapError, match="angle_increment"):
        ScanInput(0.0, math.nan, 0.1, 5.0, np.ones(3))
    with pytest.raises(CostmapError, match="1-D"):
        ScanInput(0.0, 0.1, 0.1, 5.0, np.ones((2, 3)))
    cm = centred_costmap()
    with pytest.raises(CostmapError, match="sensor pose"):
        cm.mark_and_clear(one_beam(1.0), (math.nan, 0.0, 0.0))
    with pytest.raises(CostmapError, match="robot position"):
        cm.update_origin(math.inf, 0.0)
