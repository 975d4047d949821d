"""Scenario generator: reachable start/goal, determinism, impossible settings."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from box2d_sim.errors import ScenarioError
from box2d_sim.loaders import load_model
from box2d_sim.plugins import DiffDrive
from box2d_sim.scenario import ScenarioConfig, _pick_start_goal, generate_scenario
from box2d_sim.world import World

PKG = os.path.join(os.path.dirname(__file__), os.pardir, "box2d_sim")
MODEL = load_model(os.path.join(PKG, "models", "robot.model.yaml"))


@pytest.mark.parametrize("seed", range(10))
def test_start_and_goal_are_free_far_enough_and_inside(seed):
    cfg = ScenarioConfig(num_static=25, num_moving=3, min_goal_distance=2.0, max_goal_distance=6.0)
    sc = generate_scenario(cfg, MODEL, seed)
    world = sc.world
    sx, sy, _syaw = sc.start
    gx, gy = sc.goal
    assert 2.0 <= math.hypot(gx - sx, gy - sy) <= 6.0
    assert 0 < sx < 10 and 0 < sy < 10 and 0 < gx < 10 and 0 < gy < 10
    r = MODEL.bounding_radius
    assert world.clearance(sx, sy, robots=False) >= r
    assert world.clearance(gx, gy, robots=False) >= r
    assert world.robots[sc.robot].pose == pytest.approx(sc.start, abs=1e-5)
    assert len(world.static_geometry().polygons) + len(world.static_geometry().circles) == 4 + 25
    assert world.moving_circles().shape == (3, 3)
    world.robots[sc.robot].get_plugin(DiffDrive).command(0.0, 0.0)
    assert world.step(0.2).collisions == []


def test_same_seed_same_scenario_other_seed_different():
    cfg = ScenarioConfig()
    a, b, c = (generate_scenario(cfg, MODEL, s) for s in (11, 11, 12))
    assert a.world_id == b.world_id != c.world_id
    assert a.start == b.start and a.goal == b.goal
    np.testing.assert_array_equal(a.world.static_segments(), b.world.static_segments())
    np.testing.assert_array_equal(a.world.moving_circles(), b.world.moving_circles())
    assert a.start != c.start


def test_goal_is_reachable_through_free_space():
    # Checked with an independent search (the planner package's A*) on the world's raster,
    # not with the generator's own connectivity labels.
    from drl_local_planner.global_planner import plan_path

    cfg = ScenarioConfig(num_static=40, min_goal_distance=5.0, max_goal_distance=8.0)
    for seed in range(5):
        sc = generate_scenario(cfg, MODEL, seed)
        res = 0.05
        cells = round(cfg.arena_size / res)
        grid = sc.world.rasterize(res, (0.0, 0.0), cells, cells).astype(np.int8)
        path = plan_path(grid, res, (0.0, 0.0), sc.start[:2], sc.goal, MODEL.bounding_radius)
        assert np.allclose(path[0], sc.start[:2]) and np.allclose(path[-1], sc.goal)


def test_sample_start_goal_in_a_loaded_world():
    from box2d_sim.scenario import sample_start_goal

    world = World(seed=0)
    world.bounds = (0.0, 0.0, 6.0, 4.0)
    world.add_wall("divider", (3.0, 0.0), (3.0, 2.5), 0.1)
    rng = np.random.default_rng(1)
    cfg = ScenarioConfig(min_goal_distance=2.0, max_goal_distance=5.0)
    for _ in range(10):
        start, goal = sample_start_goal(world, MODEL, cfg, rng)
        d = math.hypot(goal[0] - start[0], goal[1] - start[1])
        assert 2.0 - 1e-9 <= d <= 5.0 + 1e-9
        assert world.clearance(*start[:2], robots=False) > MODEL.bounding_radius
        assert world.clearance(*goal, robots=False) > MODEL.bounding_radius
    with pytest.raises(ScenarioError, match="no start and goal 20-30 m apart"):
        sample_start_goal(
            world, MODEL, ScenarioConfig(min_goal_distance=20, max_goal_distance=30), rng
        )


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (
            {"arena_size": 1.5, "num_static": 10, "num_moving": 0, "max_attempts": 5},
            r"cannot place 10 static obstacles of size 0\.2-0\.8 m in a 1\.5 m arena "
            r".* after 5 attempts",
        ),
        # Requests that would hold the simulator for minutes (or for ever) are refused at once.
        ({"num_static": 2**31 - 1}, r"num_static 2147483647 is above the limit of 1000"),
        ({"num_moving": 101}, r"num_moving 101 is above the limit of 100"),
        ({"arena_size": 1e300}, r"arena_size 1e\+300 m is above the limit of 50 m"),
        (
            {"arena_size": 3.0, "num_static": 500},
            r"500 static obstacles of size 0\.2-0\.8 m do not fit a 3 m arena .*at most 40",
        ),
        ({"arena_size": 5.0, "num_moving": 32}, r"32 people .* do not fit a 5 m arena .*most 31"),
        (
            {"arena_size": 5.0, "num_static": 100, "num_moving": 5},
            r"cannot place 5 people of radius 0\.25 m .* on 5 layouts",
        ),
        ({"num_static": -1}, r"num_static must be >= 0"),
        ({"num_moving": -2}, r"num_moving must be >= 0"),
        (
            {"min_goal_distance": 5.0, "max_goal_distance": 2.0},
            r"min_goal_distance 5\.0 > max_goal_distance",
        ),
        (
            {"arena_size": 2.0, "min_goal_distance": 4.0},
            r"2\.0 m arena is too small for min_goal_distance",
        ),
        ({"arena_size": -1.0}, r"arena_size must be > 0"),
        ({"static_size": (0.5, 0.1)}, r"static_size needs 0 < min <= max"),
        ({"max_attempts": 0}, r"max_attempts must be >= 1"),
    ],
)
def test_impossible_settings_raise_scenario_error(kwargs, message):
    with pytest.raises(ScenarioError, match=message):
        generate_scenario(ScenarioConfig(**kwargs), MODEL, 0)


def _pick_reference(labels, origin, res, min_distance, max_distance, gen, attempts=5):
    """Start/goal pick over the list of free cells (np.nonzero order)."""
    rows, cols = np.nonzero(labels)
    if rows.size == 0:
        return None
    xs = origin[0] + (cols + 0.5) * res
    ys = origin[1] + (rows + 0.5) * res
    for _ in range(attempts):
        i = int(gen.integers(rows.size))
        same = labels[rows, cols] == labels[rows[i], cols[i]]
        d = np.hypot(xs - xs[i], ys - ys[i])
        ok = np.flatnonzero(same & (d >= min_distance) & (d <= max_distance))
        if ok.size:
            j = int(ok[gen.integers(ok.size)])
            return (float(xs[i]), float(ys[i])), (float(xs[j]), float(ys[j]))
    return None


@pytest.mark.parametrize("bounds", [(1.0, 8.0), (3.0, 3.5), (0.0, 100.0), (40.0, 50.0)])
def test_start_goal_pick_matches_the_per_cell_reference(bounds):
    import cv2

    for seed in range(8):
        rng = np.random.default_rng(seed)
        occupied = (rng.random((60, 80)) < 0.3).astype(np.uint8)
        _, labels = cv2.connectedComponents(1 - occupied, connectivity=4)
        g1, g2 = np.random.default_rng(seed), np.random.default_rng(seed)
        ours = _pick_start_goal(labels, (0.3, -1.2), 0.05, *bounds, g1)
        assert ours == _pick_reference(labels, (0.3, -1.2), 0.05, *bounds, g2)
        assert g1.integers(2**62) == g2.integers(2**62)  # same draws taken
