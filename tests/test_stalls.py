"""training.stalls: what it says of a stalled task's last cycles."""

from __future__ import annotations

import json

import numpy as np
import pytest

from drl_local_planner.actions import ActionTable
from training import stalls
from training.stalls import STALL_WINDOW, stall_facts, summarize

V_VALUES = ActionTable().as_array()[:, 0]  # 4 speeds x 7 turn rates, v-major: 0..6 have v = 0


def cycles(actions, moved_per_cycle=0.0, wall_row=None):
    egocentric = np.zeros((60, 60), dtype=np.float32)
    if wall_row is not None:
        egocentric[wall_row, :] = 1.0  # a lethal wall across the window ahead
    q = np.full(28, -50.0)
    q[0], q[6], q[14] = -45.0, -45.5, -48.0  # in-place turns a little above driving on
    return [
        {
            "pose": (i * moved_per_cycle, 0.0, 0.0),
            "action": a,
            "q": q,
            "local_goal": (1.5, 0.0),
            "map": egocentric,
        }
        for i, a in enumerate(actions)
    ]


def test_a_left_right_turn_loop_in_front_of_a_wall_is_a_stall_with_its_facts():
    facts = stall_facts(cycles([0, 6] * 25, wall_row=27), V_VALUES, 0.1)
    assert facts is not None
    assert facts["moved"] == 0.0 and facts["in_place_share"] == 1.0
    assert facts["distinct_actions"] == 2
    assert facts["q_gap"] == 3.0  # best in place (-45) minus best moving (-48)
    assert facts["q_spread"] == 5.0
    assert abs(facts["clearance"] - 0.3) < 1e-9  # the wall 3 rows ahead of pixel (30, 30)
    assert facts["goal_behind_wall"] is True  # 1.5 m ahead, across row 27
    facts = stall_facts(cycles([0, 6] * 25), V_VALUES, 0.1)
    assert facts["clearance"] is None and facts["goal_behind_wall"] is False


def test_a_robot_that_moves_did_not_stall_and_summaries_count_shares():
    assert stall_facts(cycles([20] * STALL_WINDOW, moved_per_cycle=0.01), V_VALUES, 0.1) is None
    assert stall_facts(cycles([3]), V_VALUES, 0.1) is None  # too short to tell
    stalls = [
        {"in_place_share": 1.0, "distinct_actions": 2, "q_gap": 3.0, "q_spread": 5.0,
         "q_best": 20.0, "clearance": 0.2, "goal_behind_wall": True, "safety_stops": 0},
        {"in_place_share": 0.0, "distinct_actions": 5, "q_gap": -6.0, "q_spread": 30.0,
         "q_best": -40.0, "clearance": 0.4, "goal_behind_wall": False, "safety_stops": 40},
    ]  # fmt: skip
    s = summarize(stalls, ["timeout", "timeout", "arrived", "aborted"])
    assert (s["failed"], s["stalled"]) == (3, 2)
    assert s["two_or_fewer_actions"] == 0.5 and s["in_contact"] == 0.5
    assert s["goal_behind_wall"] == 0.5 and s["safety_stopped"] == 0.5
    assert (s["q_best_median"], s["q_best_min"]) == (-10.0, -40.0)
    assert s["q_gap_median"] == -1.5


def test_the_diagnosis_runs_the_turn_hysteresis_it_is_given(monkeypatch, tmp_path):
    built = []
    real_build = stalls.build_planner

    def recording_build(node):
        built.append(node.turn_hysteresis)
        return real_build(node)

    monkeypatch.setattr(stalls, "build_planner", recording_build)
    out = tmp_path / "stalls.json"
    args = ["--sets", "static", "--episodes", "1", "--turn-hysteresis", "0", "--json", str(out)]
    assert stalls.main(args) == 0
    assert built == [0.0]
    record = json.loads(out.read_text())
    assert record["turn_hysteresis"] == 0.0 and record["sets"]["static"]["tasks"] == 1
    with pytest.raises(SystemExit):
        stalls.main(["--turn-hysteresis", "-1"])


def test_summarize_reprints_a_record_and_names_a_file_that_is_not_one(tmp_path, capsys):
    stall = {
        "in_place_share": 1.0, "distinct_actions": 2, "q_gap": 3.0, "q_spread": 5.0,
        "q_best": 12.5, "clearance": 0.2, "goal_behind_wall": True, "safety_stops": 0,
    }  # fmt: skip
    record = {
        "command": ["python", "-m", "training.stalls", "--sets", "traps"],
        "code": {"commit": "0123456789abcdef", "dirty": False},
        "sets": {"traps": {"tasks": 3, "outcomes": {"arrived": 1, "timeout": 2},
                           "stalls": [stall], "summary": {}}},
    }  # fmt: skip
    path = tmp_path / "stalls.json"
    path.write_text(json.dumps(record))
    assert stalls.main(["--summarize", str(path)]) == 0
    out = capsys.readouterr().out
    assert "at 0123456" in out
    assert "failed   2  stalled   1" in out and "best Q 12.5 (min 12.5)" in out
    not_a_record = tmp_path / "notes.txt"
    not_a_record.write_text("hello")
    assert stalls.main(["--summarize", str(not_a_record)]) == 2
    assert "not a training.stalls record" in capsys.readouterr().err
