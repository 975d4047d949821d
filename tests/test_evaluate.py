"""training.evaluate: the deployed decision path, task suites, the pure metrics, the CLI's
checks, and in-process vs ROS-graph agreement on every planner."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from drl_local_planner.planner_config import PlannerNodeConfig, build_planner
from training import evaluate as ev

ROOT = Path(__file__).resolve().parents[1]
UNTRAINED = ROOT / "drl_local_planner/models/d3qn_untrained.pt"
SUITES = ROOT / "training/suites"


def record(ret, success, steps, collision, timeout, dw, aborted=False, stalled=False):
    return {
        "return": ret,
        "success": success,
        "steps": steps,
        "collision": collision,
        "timeout": timeout,
        "aborted": aborted,
        "stalled": stalled,
        "stationary_collision": False,
        "mean_abs_delta_w": dw,
        "safety_stops": 2,
        "score": None,
    }


# --- pure parts ------------------------------------------------------------------------------


def test_mean_abs_delta_w_starts_from_rest():
    assert ev.mean_abs_delta_w([]) == 0.0
    assert ev.mean_abs_delta_w([0.3]) == pytest.approx(0.3)  # 0 -> 0.3
    # |0.5 - 0| + |-0.5 - 0.5| + |-0.5 - -0.5| = 0.5 + 1.0 + 0.0 over 3 steps
    assert ev.mean_abs_delta_w([0.5, -0.5, -0.5]) == pytest.approx(0.5)


def test_time_normalised_score_by_hand():
    # OT = 10 m / 2 m/s = 5 s; T is clipped to [10 s, 40 s]
    assert ev.time_normalised_score(True, 20.0, 10.0) == pytest.approx(5.0 / 20.0)
    assert ev.time_normalised_score(True, 3.0, 10.0) == pytest.approx(0.5)  # clipped to 2 OT
    assert ev.time_normalised_score(True, 100.0, 10.0) == pytest.approx(5.0 / 40.0)
    assert ev.time_normalised_score(False, 20.0, 10.0) == 0.0
    assert ev.time_normalised_score(True, 20.0, None) is None


def test_summarize_hand_computed_row():
    episodes = [
        record(400.0, True, 20, False, False, 0.1),
        record(-600.0, False, 5, True, False, 0.3),
        record(-100.0, False, 300, False, True, 0.2),
        record(300.0, True, 40, False, False, 0.2),
        record(0.0, False, 75, False, False, 0.2, aborted=True, stalled=True),
    ]
    row = ev.summarize("vfh", "static", episodes, noise_std=0.1, transport="ros")
    assert row.stall_rate == pytest.approx(0.2)
    assert (row.method, row.test_set, row.episodes) == ("vfh", "static", 5)
    assert row.expected_return == pytest.approx(0.0)  # (400 - 600 - 100 + 300 + 0) / 5
    assert row.success_rate == pytest.approx(0.4)
    assert row.reach_steps == pytest.approx(30.0)  # successful episodes only: (20 + 40) / 2
    assert row.mean_abs_delta_w == pytest.approx(0.2)
    assert row.collision_rate == row.timeout_rate == row.aborted_rate == pytest.approx(0.2)
    assert row.safety_stops == pytest.approx(2.0)
    assert row.score is None
    assert (row.noise_std, row.transport) == (0.1, "ros")


def test_summarize_without_successes_and_without_episodes():
    row = ev.summarize("d3qn", "moving", [record(-1500.0, False, 300, False, True, 0.4)])
    assert math.isnan(row.reach_steps)
    # --json writes it as null: strict JSON readers refuse NaN.
    assert json.loads(json.dumps(ev.json_row(row), allow_nan=False))["reach_steps"] is None
    with pytest.raises(ValueError, match="no episodes"):
        ev.summarize("vfh", "static", [])


def test_table_names_the_transport_and_the_decision_path():
    assert ev.format_title("inprocess").startswith("transport: inprocess")
    assert "as planner_node runs it" in ev.format_title("ros")
    assert "ABLATION --no-safety" in ev.format_title("inprocess", safety=False)
    with pytest.raises(ValueError, match="transport"):
        ev.make_env(ev.generated_set("static", 0, 1), 0.0, transport="carrier-pigeon")


# --- suites -----------------------------------------------------------------------------------


def test_the_shipped_suites_load_with_fixed_starts_and_goals():
    office = ev.load_suite(SUITES / "office.yaml")
    assert [s.name for s in office] == ["office/office"]
    assert office[0].sim == {
        "generate": False,
        "world_file": str((SUITES / "worlds/office.world.yaml").resolve()),
    }
    first = office[0].tasks[0]
    assert (first.start, first.goal, first.max_steps, first.ref_length) == (
        (1.0, 1.0, 0.0),
        (10.5, 6.5),
        600,
        13.59,
    )
    assert len(ev.load_suite(SUITES / "cafeteria.yaml")[0].tasks) == 6
    generated = ev.load_suite(SUITES / "test_sets.yaml")
    assert [s.name for s in generated] == ["test/static", "test/moving"]
    assert [t.seed for t in generated[0].tasks[:2]] == [1_000_000, 1_000_001]
    assert len(generated[1].tasks) == 2000


@pytest.mark.parametrize(
    "text, message",
    [
        ("tasks: []\n", "non-empty list `tasks`"),
        ("taks: [1]\n", "non-empty list `tasks`"),
        (
            "tasks:\n  - {world: w.yaml, goal: [1, 2]}\n",
            r"tasks\[0\]: missing key\(s\) \['start'\]",
        ),
        (
            "tasks:\n  - {world: w.yaml, start: [0, 0, 0], goal: [1, 2], speed: 1}\n",
            r"tasks\[0\]: unknown key\(s\) \['speed'\]",
        ),
        ("tasks:\n  - {world: w.yaml, start: [0, 0], goal: [1, 2]}\n", r"tasks\[0\]\.start"),
        ("tasks:\n  - {world: nowhere.yaml, start: [0, 0, 0], goal: [1, 2]}\n", "no such file"),
        ("tasks:\n  - {generate: static, seeds: [1]}\n", r"tasks\[0\]\.seeds"),
        ("tasks:\n  - {generate: dense, seeds: [1, 2]}\n", "unknown test set 'dense'"),
    ],
)
def test_a_malformed_suite_names_the_task_and_the_key(tmp_path, text, message):
    (tmp_path / "w.yaml").write_text("bounds: [0, 0, 1, 1]\n")
    suite = tmp_path / "suite.yaml"
    suite.write_text(text)
    with pytest.raises(ev.SuiteError, match=message):
        ev.load_suite(suite)


def test_a_start_in_collision_or_outside_the_world_is_a_clear_error():
    task_set = ev.load_suite(SUITES / "office.yaml")[0]
    env = ev.make_env(task_set)
    planner = build_planner(PlannerNodeConfig(planner="dwa"))
    inside_desk = ev.Task(seed=0, start=(4.2, 1.2, 0.0), goal=(1.0, 1.0))
    with pytest.raises(Exception, match=r"start \(4.2, 1.2\) is in collision"):
        ev.run_task(env, planner, inside_desk)
    outside = ev.Task(seed=0, start=(20.0, 1.0, 0.0), goal=(1.0, 1.0))
    with pytest.raises(Exception, match=r"start \(20, 1\) is outside the world"):
        ev.run_task(env, planner, outside)


def test_a_fixed_task_keeps_its_start_and_goal_and_reports_every_field():
    task_set = ev.load_suite(SUITES / "office.yaml")[0]
    env = ev.make_env(task_set)
    task = ev.Task(seed=0, start=(0.8, 4.0, 0.0), goal=(11.2, 4.0), max_steps=500, ref_length=10.74)
    planner = build_planner(PlannerNodeConfig(planner="dwa"))
    rec = ev.run_task(env, planner, task)
    assert env.task.goal == (11.2, 4.0)
    assert rec["outcome"] == "arrived"
    assert rec["sim_time"] == pytest.approx(0.2 * rec["steps"])
    # The straight corridor: the driven length is close to the reference, the score is the
    # formula's.
    assert 10.0 < rec["path_length"] < 11.5
    assert rec["score"] == pytest.approx(ev.time_normalised_score(True, rec["sim_time"], 10.74))
    assert set(rec) >= {"safety_stops", "mean_abs_delta_w", "return", "reason", "aborted"}


def test_a_stalled_robot_runs_the_nodes_recovery_behaviours():
    """The node answers a goal without 0.1 m of progress in controller_patience (15 s) with
    its recovery behaviours (clear the costmap, rotate, back off) before it aborts: so does
    the evaluation, until the episode's step limit."""
    from drl_local_planner.local_planner import Decision, LocalPlanner, SafeLocalPlanner

    class Stuck(LocalPlanner):
        name = "stuck"

        def decide(self, inputs):
            return Decision(command=(0.0, 0.0))

    from drl_local_planner.planner_config import safety_config
    from drl_local_planner.safety import SafetyLayer

    def stuck():  # behind the node's own safety layer
        return SafeLocalPlanner(Stuck(), SafetyLayer(safety_config(PlannerNodeConfig())))

    env = ev.make_env(ev.generated_set("static", ev.TEST_SEED, 1))
    rec = ev.run_task(env, stuck(), ev.Task(seed=ev.TEST_SEED))
    assert rec["recoveries"][:2] == ["clear_costmap", "rotate"]
    assert rec["outcome"] == "timeout" and rec["steps"] == 300  # the paper's 60 s limit
    # Without recovery behaviours the node aborts at the first stall, after 76 cycles.
    node = PlannerNodeConfig(recovery_behaviors=[])
    rec = ev.run_task(env, stuck(), ev.Task(seed=ev.TEST_SEED), node=node)
    assert rec["outcome"] == "aborted" and rec["steps"] == 76
    assert "no progress for 15.2 s (patience 15 s)" in rec["reason"]
    assert rec["path_length"] < 0.01
    assert rec["stalled"]  # failed, and not 0.1 m moved in its last 50 cycles


# --- the command line -------------------------------------------------------------------------


def test_cli_refusals(capsys):
    with pytest.raises(SystemExit):
        ev.main(["--planners", "vfh", "--master-uri", "http://127.0.0.1:11311/"])
    assert "--master-uri is for --transport ros" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        ev.main(["--planners", "teb"])
    assert "--planners: unknown ['teb']" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        ev.main([str(UNTRAINED), "--names", "a,b"])
    assert "--names gives 2 name(s) for 1 MODEL(s)" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        ev.main([str(UNTRAINED), "--planners", "dwa"])
    assert "MODEL given but d3qn is not in --planners" in capsys.readouterr().err


def test_model_names_default_and_refusals():
    assert ev.model_names([], None, []) == []
    assert ev.model_names(["a.pt"], None, []) == ["d3qn"]
    assert ev.model_names(["a.pt", "b.pt"], None, []) == ["d3qn_1", "d3qn_2"]
    assert ev.model_names(["a.pt", "b.pt"], "clean,noisy", ["vfh"]) == ["clean", "noisy"]
    assert "used twice" in ev.model_names(["a.pt", "b.pt"], "x,x", [])
    assert "vfh used twice" in ev.model_names(["a.pt"], "vfh", ["vfh"])


def test_cli_suite_writes_every_task_and_the_command(tmp_path, capsys):
    out = tmp_path / "table.json"
    rc = ev.main(
        [
            str(UNTRAINED),
            str(UNTRAINED),
            "--names",
            "first,second",
            "--planners",
            "d3qn,dwa",
            "--suite",
            str(SUITES / "office.yaml"),
            "--tasks",
            "--json",
            str(out),
        ]
    )
    assert rc == 0
    data = json.loads(out.read_text())
    assert [r["method"] for r in data["rows"]] == ["first", "second", "dwa"]
    # One network twice on one task list: the two rows are the same numbers.
    strip = [{k: v for k, v in r.items() if k != "method"} for r in data["rows"][:2]]
    assert strip[0] == strip[1]
    assert len(data["tasks"]) == 3 * 6
    assert {t["outcome"] for t in data["tasks"]} <= set(ev.OUTCOMES)
    assert data["command"][:3] == ["python", "-m", "training.evaluate"]
    assert "commit" in data["code"]
    printed = capsys.readouterr().out
    assert "office.world#0" in printed and "decision path: planner + safety layer" in printed


def test_no_safety_ablation_is_labelled_and_lets_the_raw_command_out(tmp_path):
    out = tmp_path / "t.json"
    args = ["--planners", "dwa", "--sets", "static", "--episodes", "3", "--json", str(out)]
    assert ev.main([*args, "--no-safety"]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert rows[0]["safety"] is False and rows[0]["safety_stops"] == 0.0


# --- the two transports on the same tasks ---------------------------------------------------


@pytest.fixture
def one_torch_thread():
    # On a busy machine (other tests, the nodes' processes) torch's intra-op threads fight for
    # the cores: two threads made a forward pass ~10x slower than one.
    torch = pytest.importorskip("torch")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def both_transports(ros_master, planners, task_sets, tmp_path):
    """{transport: (rows, records)} for the same tasks."""
    out = {}
    for transport in ev.TRANSPORTS:
        records = {}
        rows = ev.evaluate(
            planners,
            task_sets,
            progress=False,
            transport=transport,
            master_uri=ros_master.uri,
            log_dir=tmp_path / transport,
            records=records,
        )
        assert all(row.transport == transport for row in rows)
        out[transport] = (rows, records)
    return out


def assert_agree(out, exact=True):
    (local_rows, local_records), (ros_rows, ros_records) = out["inprocess"], out["ros"]
    assert [(r.method, r.test_set) for r in local_rows] == [
        (r.method, r.test_set) for r in ros_rows
    ]
    # The transports are the same computation: every task ends alike, step for step.
    assert local_records.keys() == ros_records.keys()
    for key, local_eps in local_records.items():
        for a, b in zip(local_eps, ros_records[key]):
            if not exact:
                assert (a["seed"], a["outcome"]) == (b["seed"], b["outcome"]), key
                continue
            outcome = ("seed", "outcome", "steps", "safety_stops")
            assert {k: a[k] for k in outcome} == {k: b[k] for k in outcome}, key
            assert a["return"] == pytest.approx(b["return"], abs=1e-6), key
            assert a["mean_abs_delta_w"] == pytest.approx(b["mean_abs_delta_w"], abs=1e-9), key
            assert a["path_length"] == pytest.approx(b["path_length"], abs=1e-6), key


def node_planners(**models):
    return {k: build_planner(PlannerNodeConfig(planner=k, model=m)) for k, m in models.items()}


@pytest.mark.ros
def test_classical_planners_agree_through_both_transports(ros_master, rospy_client, tmp_path):
    planners = node_planners(vfh="", dwa="")  # the scan and the laser's pose; the costmap
    sets = [ev.generated_set(name, ev.TEST_SEED, 5) for name in ("static", "moving")]
    out = both_transports(ros_master, planners, sets, tmp_path)
    assert_agree(out)
    rows = out["ros"][0]
    # Not a degenerate comparison: the seeds hold successes and failures alike.
    assert any(r.success_rate > 0 for r in rows) and any(r.success_rate < 1 for r in rows)


@pytest.mark.ros
def test_learned_planners_agree_through_both_transports_on_a_suite(
    ros_master, rospy_client, tmp_path, one_torch_thread
):
    planners = node_planners(d3qn="", ppo="")  # the shipped models, as the node runs them
    suite = ev.load_suite(SUITES / "office.yaml")[0]
    suite.tasks = suite.tasks[:2]
    for task in suite.tasks:
        task.max_steps = 60  # the agreement, not the outcome, is what is tested
    out = both_transports(ros_master, planners, [suite], tmp_path)
    # World-file tasks agree step for step too. They parted by millimetres once: the robot
    # started on a cell edge, and a beam along that edge fell on either side of it by the
    # float32 rounding of the LaserScan angles (the sim now casts along the message's angles).
    assert_agree(out)
    out = both_transports(
        ros_master, planners, [ev.generated_set("static", ev.TEST_SEED, 2)], tmp_path
    )
    assert_agree(out)


def test_a_small_world_without_random_pairs_loads_and_takes_a_given_task(tmp_path):
    """A valid world with no random start/goal pair 1-8 m apart used to fail to load."""
    from box2d_sim.simulation import Simulation, SimulationConfig

    model = ROOT / "box2d_sim/models/robot.model.yaml"
    world = tmp_path / "closet.world.yaml"
    world.write_text(
        "bounds: [0.0, 0.0, 1.2, 1.2]\n"
        f"robots:\n  - {{name: robot, model: {model}, pose: [0.4, 0.6, 0.0]}}\n"
    )
    sim = Simulation(SimulationConfig(world_file=str(world)))
    assert sim.robot_pose()[:2] == pytest.approx((0.4, 0.6))
    episode = sim.reset(seed=1, start=(0.4, 0.6, 0.0), goal=(0.9, 0.6))
    assert episode.goal == (0.9, 0.6) and sim.robot_pose()[:2] == pytest.approx((0.4, 0.6))
    with pytest.raises(Exception, match="no start and goal"):
        sim.reset(seed=2)  # a random pair is still asked for, and there is none
    with pytest.raises(Exception, match=r"~start_pose is for a world file"):
        Simulation(SimulationConfig(generate=True, start_pose=[1.0, 1.0, 0.0]))
