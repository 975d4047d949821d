"""tools/plot_trajectories.py: the deployed path's poses (run_task's trace) drawn per set."""

from __future__ import annotations

import runpy
from pathlib import Path

import numpy as np

from training.evaluate import TEST_SEED, build_planners, generated_set, make_env, run_task

TOOL = Path(__file__).resolve().parents[1] / "tools" / "plot_trajectories.py"


def test_the_trace_is_the_robot_s_pose_at_the_start_and_after_every_period():
    task_set = generated_set("static", TEST_SEED, 1)
    planner = build_planners([], [], ["dwa"], None, "torch")["dwa"]
    env = make_env(task_set)
    try:
        trace = []
        record = run_task(env, planner, task_set.tasks[0], trace=trace)
        end = np.asarray(env.sim.robot_pose())
    finally:
        env.close()
    poses = np.asarray(trace)
    assert poses.shape == (record["steps"] + 1, 3)
    steps = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    assert np.isclose(np.sum(steps), record["path_length"])
    np.testing.assert_allclose(poses[-1], end)
    assert record["outcome"] == "arrived"  # DWA reaches this task (the tool's figure shows it)


def test_the_tool_draws_a_panel_per_set(tmp_path, capsys):
    out = tmp_path / "trajectories.png"
    module = runpy.run_path(str(TOOL), run_name="plot_trajectories")
    assert module["main"]([str(out), "--planners", "dwa", "--sets", "static,traps"]) == 0
    assert out.stat().st_size > 20_000
    printed = capsys.readouterr().out
    assert "static: dwa arrived" in printed and "traps: dwa " in printed
