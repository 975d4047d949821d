"""drl_local_planner.run_metrics: the one success rule and per-goal summary that bringup and
bag_eval share, checked against numbers computed by hand."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from drl_local_planner import bag_eval, bringup, global_planner
from drl_local_planner.run_metrics import goal_outcome, goal_success, path_length, summarize_goals


def test_path_length_of_a_polyline():
    assert path_length(np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])) == pytest.approx(7.0)
    assert path_length(np.zeros((1, 2))) == 0.0
    assert path_length(np.zeros((0, 2))) == 0.0
    # x, y, yaw rows: only x and y count.
    assert path_length(np.array([[0.0, 0.0, 1.0], [0.0, 2.0, -1.0]])) == pytest.approx(2.0)


def test_every_tool_uses_the_shared_functions():
    assert bringup.path_length is path_length
    assert global_planner.path_length is path_length
    assert bag_eval.path_length is path_length
    assert bag_eval.summarize_goals is summarize_goals


def test_success_rule():
    assert goal_success(True, 0)
    assert not goal_success(True, 1)  # reached, but touched something on the way (BARN)
    assert not goal_success(True, 0, timed_out=True)
    assert not goal_success(False, 0)
    assert [goal_outcome(*a) for a in [(True, 0), (True, 2), (True, 0, True), (False, 0)]] == [
        "success",
        "collision",
        "timeout",
        "aborted",
    ]


@dataclass
class _Goal:
    success: bool
    time_s: float
    path_length_m: float
    collisions: int


def test_summary_by_hand():
    goals = [_Goal(True, 4.0, 2.0, 0), _Goal(False, 10.0, 1.5, 1), _Goal(True, 6.0, 3.0, 0)]
    summary = summarize_goals(goals)
    assert summary == {
        "goals": 3,
        "successes": 2,
        "success_rate": pytest.approx(2 / 3),
        "mean_time_s": pytest.approx(20.0 / 3),
        "mean_success_time_s": pytest.approx(5.0),
        "total_path_m": pytest.approx(6.5),
        "collisions": 1,
    }
    empty = summarize_goals([])
    assert empty["success_rate"] is None and empty["mean_time_s"] is None
