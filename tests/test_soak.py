"""tools/soak.py's pure part: the goal draw, outcomes, memory growth and latency windows."""

from __future__ import annotations

import importlib.util
import math

import numpy as np
import pytest

from tests.rosgraph_harness import REPO_ROOT


def _soak():
    spec = importlib.util.spec_from_file_location("soak", REPO_ROOT / "tools" / "soak.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


soak = _soak()


def _two_rooms():
    """8 x 4 m at 0.05 m: walls around, a closed wall at x = 4 m (two rooms, no door)."""
    grid = np.zeros((80, 160), dtype=np.int8)
    grid[:2, :] = grid[-2:, :] = grid[:, :2] = grid[:, -2:] = 100
    grid[:, 79:81] = 100
    return grid


def test_goals_are_free_reachable_and_in_range():
    grid = _two_rooms()
    goals = soak.soak_goals(grid, 0.05, (0.0, 0.0), (1.0, 1.0), 50, seed=3)
    assert len(goals) == 50
    previous = (1.0, 1.0)
    for x, y in goals:
        assert x < 4.0 - soak.GOAL_CLEARANCE_M + 0.05  # never in the room behind the wall
        assert min(x, y, 4.0 - x, 4.0 - y) >= soak.GOAL_CLEARANCE_M - 0.05
        assert 1.5 - 1e-9 <= math.hypot(x - previous[0], y - previous[1]) <= 6.0 + 1e-9
        previous = (x, y)
    assert goals == soak.soak_goals(grid, 0.05, (0.0, 0.0), (1.0, 1.0), 50, seed=3)
    assert goals != soak.soak_goals(grid, 0.05, (0.0, 0.0), (1.0, 1.0), 50, seed=4)


def test_goal_draw_refuses_a_start_in_an_obstacle():
    with pytest.raises(ValueError, match="not in the footprint's free space"):
        soak.soak_goals(_two_rooms(), 0.05, (0.0, 0.0), (4.0, 2.0), 5, seed=0)


def _goal(**fields):
    goal = {"success": False, "collisions": 0, "state": "ABORTED", "reason": ""}
    goal.update(fields)
    return goal


def test_outcomes():
    assert soak.outcome(_goal(success=True, state="SUCCEEDED")) == "success"
    assert soak.outcome(_goal(state="SUCCEEDED", collisions=1)) == "collision"
    assert soak.outcome(_goal(state="TIMEOUT")) == "timeout"
    stalled = "no progress for 15.0 s (patience 15 s) (recovery behaviours tried: rotate)"
    assert soak.outcome(_goal(reason=stalled)) == "stall"
    assert soak.outcome(_goal(reason="goal rejected: no path")) == "aborted"


def test_rss_growth_slope_and_halves():
    t = np.arange(0.0, 3600.0, 10.0)
    leak = soak.rss_growth([(s, 100.0 + 2.0 * s / 3600.0) for s in t])  # 2 MB per hour
    assert leak["slope_mb_per_h"] == pytest.approx(2.0, rel=1e-6)
    assert leak["half_difference_mb"] == pytest.approx(0.9, abs=0.02)
    # Start-up growth, then flat: the warm-up is left out, so no slope remains.
    warm = soak.rss_growth([(s, 120.0 if s > 200.0 else 100.0 + s / 10.0) for s in t])
    assert warm["growth_mb"] == pytest.approx(20.0)
    assert warm["slope_mb_per_h"] == pytest.approx(0.0, abs=1e-9)
    assert soak.rss_growth([(0.0, 1.0)]) == {"samples": 1}


def test_latency_windows_are_the_first_and_last_tenth():
    samples = [(float(i), 1.0 if i < 10 else (9.0 if i >= 90 else 5.0)) for i in range(100)]
    w = soak.windows(samples, 0.0, 99.0)
    assert w["start"]["p50"] == 1.0 and w["end"]["p50"] == 9.0
    assert w["all"]["n"] == 100
    assert soak.windows([], 0.0, 1.0)["start"] is None


def test_input_faults_are_read_from_the_planner_log():
    log = (
        "[WARN] [1797759628.0, 12.4]: command zeroed: costmap is 0.62 s old (timeout 0.50 s)\n"
        "[WARN] [1797759629.0, 13.0]: command zeroed: stop zone: lethal cell ahead\n"
        "[INFO] [1797759630.0, 14.0]: new goal (1.00, 2.00) in map\n"
        "[WARN] [1797759631.0, 15.2]: command zeroed: no odom received yet\n"
    )
    assert soak.input_faults(log) == [12.4, 15.2]
    assert soak.log_problems("Traceback (most recent call last):\n")["exception"] == 1


def test_traced_node_names_files_without_this_machines_folders():
    spec = importlib.util.spec_from_file_location(
        "traced_node", REPO_ROOT / "tools" / "traced_node.py"
    )
    traced = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(traced)
    here = REPO_ROOT / "drl_local_planner" / "src" / "drl_local_planner" / "planner_node.py"
    assert traced.short_name(str(here)) == "drl_local_planner/src/drl_local_planner/planner_node.py"
    assert traced.short_name("/usr/lib/python3/dist-packages/rospy/topics.py") == "rospy/topics.py"
    assert traced.short_name("/opt/x/lib/python3.11/threading.py") == "threading.py"
