"""The free-space goal distance and the path-progress reward built on it."""

from __future__ import annotations

import math
import runpy
from pathlib import Path

import numpy as np
import pytest

from training.envs import InProcessNavEnv, NavEnvConfig, NavTask, RewardConfig
from training.goal_distance import GoalDistanceField

RESOLUTION = 0.05
RADIUS = 0.2


def _grid(size_m: float = 10.0) -> np.ndarray:
    cells = round(size_m / RESOLUTION)
    return np.zeros((cells, cells), dtype=np.int8)


def _fill(grid: np.ndarray, x0: float, y0: float, x1: float, y1: float) -> None:
    """Mark the box [x0, x1] x [y0, y1] (metres) occupied."""
    c = [round(v / RESOLUTION) for v in (x0, y0, x1, y1)]
    grid[c[1] : c[3], c[0] : c[2]] = 100


def _u_trap() -> np.ndarray:
    """A U open to the left (x = 3 .. 6, y = 3.5 .. 6.5) with the goal beyond its base."""
    grid = _grid()
    _fill(grid, 3.0, 3.5, 6.0, 3.6)  # lower arm
    _fill(grid, 3.0, 6.4, 6.0, 6.5)  # upper arm
    _fill(grid, 5.9, 3.5, 6.0, 6.5)  # base, between the robot and the goal
    return grid


def test_in_open_space_it_is_the_straight_distance():
    field = GoalDistanceField(_grid(), RESOLUTION, (0.0, 0.0), (8.0, 7.0), RADIUS)
    for xy in [(1.0, 1.0), (5.0, 2.0), (7.9, 7.1), (2.3, 8.6)]:
        straight = math.hypot(8.0 - xy[0], 7.0 - xy[1])
        assert field.distance(xy) == pytest.approx(straight, rel=0.03, abs=0.05)
    assert field.distance((8.0, 7.0)) < 0.05


def test_behind_a_wall_it_is_the_way_round():
    grid = _grid()
    _fill(grid, 4.95, 2.0, 5.05, 8.0)  # a wall across the straight line
    field = GoalDistanceField(grid, RESOLUTION, (0.0, 0.0), (8.0, 5.0), RADIUS)
    # Round the nearer end, clearing it by the robot's radius: 2 legs to (5, 8.2).
    way_round = math.hypot(3.0, 3.2) + math.hypot(3.0, 3.2)
    assert field.distance((2.0, 5.0)) == pytest.approx(way_round, rel=0.03)
    assert field.distance((2.0, 5.0)) > math.hypot(6.0, 0.0) + 1.0


def test_in_a_u_trap_the_way_out_is_progress_and_the_straight_line_is_not():
    goal = (8.0, 5.0)
    field = GoalDistanceField(_u_trap(), RESOLUTION, (0.0, 0.0), goal, RADIUS)
    # From the bottom of the trap towards its mouth, away from the goal.
    inside, towards_mouth = (5.5, 5.0), (4.5, 5.0)
    assert math.dist(towards_mouth, goal) > math.dist(inside, goal)
    assert field.distance(towards_mouth) < field.distance(inside)
    # The potential falls monotonically along the way out and round the arm.
    way = [(5.5, 5.0), (4.0, 5.0), (2.5, 5.0), (2.5, 7.0), (4.5, 7.0), (6.5, 7.0), (8.0, 5.0)]
    values = [field.distance(p) for p in way]
    assert all(b < a for a, b in zip(values, values[1:])), values


def test_a_robot_grazing_an_inflated_cell_still_has_a_continuous_value():
    grid = _grid()
    _fill(grid, 4.95, 2.0, 5.05, 8.0)
    field = GoalDistanceField(grid, RESOLUTION, (0.0, 0.0), (8.0, 5.0), RADIUS)
    touching, clear = (4.85, 5.0), (4.70, 5.0)  # 0.10 and 0.25 m from the wall's face
    assert np.isfinite(field.field).all()
    assert abs(field.distance(touching) - field.distance(clear)) < 0.2
    # Off the map: the edge value plus the straight distance out to the point.
    assert field.distance((-1.0, 5.0)) == pytest.approx(field.distance((0.0, 5.0)) + 1.0, abs=0.05)


def test_bad_maps_are_named():
    with pytest.raises(ValueError, match="outside the map"):
        GoalDistanceField(_grid(), RESOLUTION, (0.0, 0.0), (12.0, 5.0), RADIUS)
    with pytest.raises(ValueError, match="non-empty 2-D"):
        GoalDistanceField(np.zeros((0, 3)), RESOLUTION, (0.0, 0.0), (0.0, 0.0), RADIUS)
    with pytest.raises(ValueError, match="progress"):
        RewardConfig(progress="geodesic")


def test_path_progress_pays_for_the_way_out_of_a_trap():
    static = (_u_trap(), RESOLUTION, (0.0, 0.0))
    rewards = {}
    for measure in ("straight", "path"):
        task = NavTask(RewardConfig(progress=measure), max_steps=10)
        task.start((5.5, 5.0), (8.0, 5.0), static=static, robot_radius=RADIUS)
        rewards[measure], terminated, _, facts = task.step((5.0, 5.0), collided=False)
        assert not terminated
        assert facts["distance"] == pytest.approx(3.0)  # the facts keep the straight line
    assert rewards["straight"] == pytest.approx(-5.0 - 50.0)
    # The way out bends towards the arm's tip, so 0.5 m along x gains a little less.
    assert 30.0 < rewards["path"] + 5.0 <= 50.0 + 1.0
    with pytest.raises(ValueError, match="static map"):
        NavTask(RewardConfig(progress="path"), max_steps=10).start((0.0, 0.0), (1.0, 1.0))


def test_the_env_trains_on_path_progress():
    cfg = NavEnvConfig(
        sim={"generate": True, "num_static_obstacles": 6, "max_goal_distance": 4.0},
        reward={"progress": "path"},
    )
    env = InProcessNavEnv(cfg)
    env.reset(seed=3)
    start_potential = env.task.previous_distance
    # The free-space distance is never shorter than the straight one.
    assert start_potential >= env.task.distance(env.sim.robot_pose()[:2]) - 0.05
    _, reward, *_ = env.step(0)
    assert np.isfinite(reward)
    assert env.task.goal_distance is not None


def test_the_tool_draws_both_potentials_of_a_u_trap_world(tmp_path):
    tool = Path(__file__).resolve().parents[1] / "tools" / "plot_goal_distance.py"
    module = runpy.run_path(str(tool), run_name="plot_goal_distance")
    _, scenario = module["first_u_trap"](0)
    assert "passages" not in scenario.features
    out = tmp_path / "goal_distance.png"
    assert module["main"]([str(out)]) == 0
    assert out.stat().st_size > 20_000
