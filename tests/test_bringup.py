"""bringup: pure metric/plot helpers, goal parsing, and the whole orchestrator as a subprocess."""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import List

import numpy as np
import pytest

from drl_local_planner.bringup import (
    GoalsError,
    count_collision_events,
    default_goals_file,
    draw_trajectory_png,
    format_summary,
    goal_result_from_arrays,
    goal_yaws,
    load_goals_file,
    main,
    parse_goals,
    path_length,
    summarize,
)

REPO_ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = REPO_ROOT / "drl_local_planner" / "scripts"
SUMMARY_RE = re.compile(r"^summary: (\d+)/(\d+) goals succeeded", re.MULTILINE)


# ----------------------------------------------------------------------------- pure helpers


def test_path_length_of_hand_made_polyline():
    assert path_length(np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])) == pytest.approx(7.0)
    assert path_length(np.zeros((1, 2))) == 0.0
    assert path_length(np.zeros((0, 2))) == 0.0


def test_collision_events_merge_consecutive_periods():
    assert count_collision_events(np.array([])) == 0
    # One contact over three control periods, a second one later, a third at the end.
    assert count_collision_events(np.array([0.0, 0.2, 0.4, 2.0, 2.2, 5.0])) == 3
    # Several contact points of one message share its time: still one contact.
    assert count_collision_events(np.array([1.0, 1.0, 1.0])) == 1


def _tour():
    """Robot drives 1 m/s along +x for 4 s (goal 1), then 3 s along +y (goal 2), then sits."""
    t = np.arange(0.0, 10.01, 0.5)
    x = np.minimum(t, 4.0)
    y = np.clip(t - 4.0, 0.0, 3.0)
    return t, np.stack([x, y], axis=1)


def test_goal_metrics_and_summary_on_hand_made_trajectory():
    t, xy = _tour()
    coll_t = np.array([5.0, 5.0, 5.2, 9.5])
    coll_xy = np.array([[4.1, 1.0], [4.1, 1.1], [np.nan, np.nan], [4.0, 3.1]])
    first = goal_result_from_arrays(0, (4.0, 0.0), "SUCCEEDED", 0.0, 4.0, t, xy, coll_t, coll_xy)
    second = goal_result_from_arrays(
        1, (4.0, 3.0), "SUCCEEDED", 4.0, 7.0, t, xy, coll_t, coll_xy, reason="goal reached"
    )
    third = goal_result_from_arrays(2, (9.0, 9.0), "TIMEOUT", 7.0, 10.0, t, xy, coll_t, coll_xy)

    assert first.path_length_m == pytest.approx(4.0)
    assert first.time_s == pytest.approx(4.0)
    assert first.collisions == 0 and first.success
    assert first.final_distance_m == pytest.approx(0.0)
    assert first.outcome == "SUCCEEDED"

    assert second.path_length_m == pytest.approx(3.0)
    assert second.collisions == 1  # 5.0 and 5.2 are one contact
    assert second.collision_points == [(4.1, 1.0), (4.1, 1.1)]  # the NaN row is dropped
    assert second.reached and not second.success
    assert second.outcome == "SUCCEEDED COLLISION-seen"

    assert third.path_length_m == pytest.approx(0.0)
    assert third.collisions == 1
    assert third.final_distance_m == pytest.approx(math.hypot(5.0, 6.0))

    summary = summarize([first, second, third])
    assert summary["goals"] == 3
    assert summary["successes"] == 1
    assert summary["reached"] == 2
    assert summary["success_rate"] == pytest.approx(1 / 3)
    assert summary["mean_time_s"] == pytest.approx((4.0 + 3.0 + 3.0) / 3)
    assert summary["mean_success_time_s"] == pytest.approx(4.0)
    assert summary["total_path_m"] == pytest.approx(7.0)
    assert summary["collisions"] == 2
    assert summary["timeouts"] == 1
    assert format_summary(summary).startswith(
        "summary: 1/3 goals succeeded (2 reached), mean time 3.3 s, total path 7.00 m, 2 collisions"
    )
    assert json.loads(json.dumps(third.to_dict()))["state"] == "TIMEOUT"


def test_summary_of_no_goals():
    summary = summarize([])
    assert summary["goals"] == 0 and summary["mean_time_s"] is None
    assert "0/0 goals succeeded" in format_summary(summary)


def test_goal_yaws_point_from_the_previous_goal():
    yaws = goal_yaws((1.0, 1.0), [(2.0, 1.0), (2.0, 3.0), (2.0, 3.0)])
    assert yaws == pytest.approx([0.0, math.pi / 2, 0.0])


def test_trajectory_png_is_written(tmp_path):
    import matplotlib.image

    t, xy = _tour()
    grid = np.zeros((200, 200), dtype=np.int16)
    grid[:, :3] = 100
    grid[50:60, 50:60] = 100
    grid[150:, 150:] = -1
    out = tmp_path / "trajectory.png"
    draw_trajectory_png(
        out,
        [xy[t <= 4.0], xy[(t >= 4.0) & (t <= 7.0)]],
        [(4.0, 0.0), (4.0, 3.0)],
        start=(0.0, 0.0),
        grid=grid,
        resolution=0.05,
        origin=(-1.0, -1.0),
        collision_xy=np.array([[4.1, 1.0]]),
        title="1/2 goals succeeded",
    )
    assert out.stat().st_size > 10_000
    image = matplotlib.image.imread(str(out))
    assert image.shape[0] >= 400 and image.shape[1] >= 400
    assert image[..., :3].std() > 0.05  # not a blank canvas


def test_trajectory_png_without_map_or_points(tmp_path):
    out = tmp_path / "empty.png"
    draw_trajectory_png(out, [np.zeros((0, 2))], [(1.0, 2.0)])
    assert out.stat().st_size > 1_000


# ----------------------------------------------------------------------------- goals


def test_parse_goals():
    assert parse_goals("1,2 3.5,-1") == [(1.0, 2.0), (3.5, -1.0)]
    assert parse_goals(" 1,2;3,4 ") == [(1.0, 2.0), (3.0, 4.0)]


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "no goals"),
        ("1", r"entry 1 '1': expected x,y, got 1"),
        ("1,2 1,2,3", r"entry 2 '1,2,3': expected x,y, got 3"),
        ("a,b", "not a number"),
        ("nan,1", "finite"),
        ("1,inf", "finite"),
    ],
)
def test_parse_goals_errors(text, match):
    with pytest.raises(GoalsError, match=match):
        parse_goals(text)


def test_load_goals_file(tmp_path):
    good = tmp_path / "goals.yaml"
    good.write_text("frame: map\ngoals:\n  - [1, 2]\n  - [3.5, 4]\n")
    assert load_goals_file(good) == [(1.0, 2.0), (3.5, 4.0)]


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("goals: []\n", "non-empty list"),
        ("frame: odom\ngoals: [[1, 2]]\n", "frame must be 'map'"),
        ("goal: [[1, 2]]\n", "'goals' list"),
        ("goals: [[1, 2]]\nextra: 1\n", "unknown key.*extra"),
        ("goals: [[1, 2], 3]\n", "goal 2 must be"),
        ("goals: [[1, 2, 3]]\n", "goal 1: expected x,y"),
        ("goals: [[1, 2\n", "not valid YAML"),
    ],
)
def test_load_goals_file_errors(tmp_path, content, match):
    bad = tmp_path / "bad.yaml"
    bad.write_text(content)
    with pytest.raises(GoalsError, match=match):
        load_goals_file(bad)
    with pytest.raises(GoalsError, match="cannot read"):
        load_goals_file(tmp_path / "missing.yaml")


def test_demo_goals_are_free_and_reachable_in_default_world():
    from box2d_sim.loaders import load_world
    from box2d_sim.simulation import default_world_file

    goals = load_goals_file(default_goals_file())
    assert 4 <= len(goals) <= 5
    world, _ = load_world(default_world_file()).build(0)
    start = (1.0, 1.0)
    for goal in goals:
        assert 0.5 < goal[0] < 9.5 and 0.5 < goal[1] < 9.5
        assert world.clearance(goal[0], goal[1], robots=False) > 0.4, goal
        assert math.hypot(goal[0] - start[0], goal[1] - start[1]) > 1.0


def test_cli_usage_errors(capsys, tmp_path):
    assert main(["--goals", "1,2,3", "--output", str(tmp_path / "o")]) == 2
    assert "expected x,y" in capsys.readouterr().err
    assert main(["--goals", "1,2", "--world", str(tmp_path / "nope.yaml")]) == 2
    assert "--world: no such file" in capsys.readouterr().err
    assert main(["--goals", "1,2", "--goal-timeout", "0"]) == 2
    assert "--goal-timeout must be > 0" in capsys.readouterr().err
    assert main(["--help"]) == 0
    assert "--real-time-factor" in capsys.readouterr().out
    assert not (tmp_path / "o").exists()


# ----------------------------------------------------------------------------- end to end

FAKE_PLANNER = textwrap.dedent(
    """
    # A minimal move_base: drives forward for 1 s and succeeds; x < 0 aborts; x > 50 runs
    # until cancelled (the timeout path).
    import time

    import actionlib
    import rospy
    from geometry_msgs.msg import Twist
    from move_base_msgs.msg import MoveBaseAction, MoveBaseResult

    rospy.init_node("planner")
    rospy.set_param("~model_trained", False)
    pub = rospy.Publisher("cmd_vel", Twist, queue_size=1)


    def execute(goal):
        x = goal.target_pose.pose.position.x
        if x < 0:
            server.set_aborted(MoveBaseResult(), text="fake: goal outside the world")
            return
        end = time.monotonic() + (1e9 if x > 50 else 1.0)
        while time.monotonic() < end and not rospy.is_shutdown():
            if server.is_preempt_requested():
                pub.publish(Twist())
                server.set_preempted(MoveBaseResult(), text="fake: preempted")
                return
            cmd = Twist()
            cmd.linear.x = 0.3
            pub.publish(cmd)
            time.sleep(0.05)
        pub.publish(Twist())
        server.set_succeeded(MoveBaseResult(), text="fake: goal reached")


    server = actionlib.SimpleActionServer("move_base", MoveBaseAction, execute, auto_start=False)
    server.start()
    rospy.spin()
    """
)


def _env() -> dict:
    env = dict(os.environ)
    # The source-tree script starts with `/usr/bin/env python3`: make that this venv's python.
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _processes_mentioning(text: str) -> List[str]:
    """Command lines of live processes whose command line or environment contains text."""
    found = []
    needle = text.encode()
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            cmdline = (proc / "cmdline").read_bytes()
            environ = (proc / "environ").read_bytes()
            state = (proc / "stat").read_text().split(") ", 1)[1][0]
        except (OSError, IndexError):
            continue
        if state != "Z" and (needle in cmdline or needle in environ):
            found.append(cmdline.replace(b"\0", b" ").decode(errors="replace"))
    return found


def _assert_nothing_left(out: Path) -> None:
    deadline = time.monotonic() + 5.0
    while _processes_mentioning(str(out)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _processes_mentioning(str(out)) == []


def _bringup(args: List[str], cwd: Path, timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["rosrun", "drl_local_planner", "bringup", *args],
        cwd=str(cwd),
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        timeout=timeout,
        check=False,
    )


def _bag_topics(bag: Path) -> set:
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        return {c.topic for c in reader.connections if reader.topics[c.topic].msgcount}


@pytest.mark.ros
def test_bringup_with_fake_planner_reports_success_abort_and_timeout(tmp_path):
    fake = tmp_path / "fake_planner.py"
    fake.write_text(FAKE_PLANNER)
    out = tmp_path / "out"
    proc = _bringup(
        [
            "--goals",
            "2,1 -1,1 99,1",
            "--goal-timeout",
            "3",
            "--real-time-factor",
            "2",
            "--output",
            str(out),
            "--planner-command",
            f"{sys.executable} {fake}",
            "--costmap-command",
            "none",
        ],
        tmp_path,
        timeout=120,
    )
    log = proc.stdout
    assert proc.returncode == 0, log
    assert SUMMARY_RE.search(log).groups() == ("1", "3"), log
    lines = [line for line in log.splitlines() if line.startswith("goal ")]
    assert len(lines) == 3, log
    assert "SUCCEEDED" in lines[0] and "fake: goal reached" in lines[0]
    assert "ABORTED" in lines[1] and "outside the world" in lines[1]
    assert "TIMEOUT" in lines[2] and "cancelled" in lines[2]

    metrics = json.loads((out / "metrics.json").read_text())
    assert [g["state"] for g in metrics["goals"]] == ["SUCCEEDED", "ABORTED", "TIMEOUT"]
    assert metrics["goals"][0]["path_length_m"] > 0.05  # it drove forward
    assert metrics["goals"][2]["time_s"] == pytest.approx(3.0, abs=0.5)
    assert metrics["model"]["trained"] is False
    assert metrics["summary"]["goals"] == 3
    assert (out / "trajectory.png").stat().st_size > 10_000
    assert not (out / "run.bag.active").exists()
    topics = _bag_topics(out / "run.bag")
    assert {"/odom", "/cmd_vel", "/scan", "/move_base/goal", "/move_base/result"} <= topics
    for name in ("rosmaster", "sim_node", "planner_node", "rosbag_record"):
        assert (out / "logs" / f"{name}.log").exists()
    assert f"output folder {out}" in log
    _assert_nothing_left(out)


@pytest.mark.ros
def test_bringup_ctrl_c_stops_everything_and_closes_the_bag(tmp_path):
    fake = tmp_path / "fake_planner.py"
    fake.write_text(FAKE_PLANNER)
    out = tmp_path / "out"
    args = ["--goals", "99,1", "--goal-timeout", "1000", "--output", str(out)]
    args += ["--planner-command", f"{sys.executable} {fake}", "--costmap-command", "none"]
    proc = subprocess.Popen(
        ["rosrun", "drl_local_planner", "bringup", *args],
        cwd=str(tmp_path),
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        seen = []
        deadline = time.monotonic() + 60
        for line in proc.stdout:
            seen.append(line)
            if "graph up" in line or time.monotonic() > deadline:
                break
        assert any("graph up" in line for line in seen), "".join(seen)
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        rest, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    log = "".join(seen) + rest
    assert proc.returncode == 130, log
    assert "interrupted" in log
    assert (out / "run.bag").exists() and not (out / "run.bag.active").exists(), log
    assert "/odom" in _bag_topics(out / "run.bag")
    _assert_nothing_left(out)


@pytest.mark.ros
def test_bringup_end_to_end_with_the_real_nodes(tmp_path):
    if not ((SCRIPTS / "planner_node").exists() and (SCRIPTS / "costmap_node").exists()):
        pytest.skip("planner_node not yet available")
    out = tmp_path / "out"
    proc = _bringup(
        [
            "--goals",
            "2.0,1.0 2.0,2.0",
            "--goal-timeout",
            "20",
            "--real-time-factor",
            "2",
            "--output",
            str(out),
        ],
        tmp_path,
        timeout=240,
    )
    log = proc.stdout
    assert proc.returncode == 0, log
    match = SUMMARY_RE.search(log)
    assert match is not None and match.group(2) == "2", log
    metrics = json.loads((out / "metrics.json").read_text())
    assert len(metrics["goals"]) == 2
    # The shipped model is the default and it is trained: it reaches these two easy goals
    # (open floor next to the start) with time to spare.
    assert metrics["model"]["trained"] is True, metrics["model"]
    assert metrics["model"]["path"].endswith("d3qn.pt")
    assert [g["state"] for g in metrics["goals"]] == ["SUCCEEDED", "SUCCEEDED"], log
    assert (out / "trajectory.png").stat().st_size > 10_000
    assert not (out / "run.bag.active").exists()
    topics = _bag_topics(out / "run.bag")
    assert {"/odom", "/cmd_vel"} <= topics, topics
    for name in ("sim_node", "costmap_node", "planner_node", "rosbag_record"):
        assert (out / "logs" / f"{name}.log").exists()
    _assert_nothing_left(out)


def test_bringup_refuses_a_real_time_factor_of_zero_and_checks_the_start(capsys):
    from drl_local_planner.bringup import _parse_options

    with pytest.raises(SystemExit):
        _parse_options(["--real-time-factor", "0"])
    assert "--real-time-factor 0 is refused" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _parse_options(["--start", "1,2"])
    assert '--start must be "x,y,yaw"' in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _parse_options(["--start", "1,2,0"])
    assert "--start needs --world" in capsys.readouterr().err
    opts = _parse_options(["--planner", "dwa", "--real-time-factor", "2"])
    assert (opts.planner, opts.real_time_factor, opts.start) == ("dwa", 2.0, None)


def test_trajectory_png_legend_stays_short_with_many_goals(tmp_path, monkeypatch):
    """Finding 7: a 70-goal soak drew 70 legend rows; past LEGEND_GOALS the goals share a
    colour bar and the legend keeps start, collisions and goals."""
    import matplotlib.pyplot as plt

    from drl_local_planner.bringup import LEGEND_GOALS

    figures = []
    monkeypatch.setattr(plt, "close", figures.append)
    rng = np.random.default_rng(0)
    goals = [tuple(p) for p in rng.uniform(0, 10, size=(70, 2))]
    segments = [rng.uniform(0, 10, size=(5, 2)) for _ in goals]
    out = tmp_path / "many.png"
    draw_trajectory_png(out, segments, goals, start=(1.0, 1.0), collision_xy=np.ones((1, 2)))
    assert out.stat().st_size > 0
    labels = [t.get_text() for t in figures[0].axes[0].get_legend().get_texts()]
    assert labels == ["start", "collision", "goals"]
    assert any(ax.get_ylabel() == "goal number" for ax in figures[0].axes)
    figures.clear()
    few = goals[:LEGEND_GOALS]
    draw_trajectory_png(tmp_path / "few.png", segments[:LEGEND_GOALS], few, start=(1.0, 1.0))
    labels = [t.get_text() for t in figures[0].axes[0].get_legend().get_texts()]
    assert labels[:LEGEND_GOALS] == [f"goal {i + 1}" for i in range(LEGEND_GOALS)]
    for fig in figures:
        fig.clf()
