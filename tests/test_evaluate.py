"""training.evaluate: the pure metrics, the CLI's checks, and in-process vs ROS-graph agreement."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from training import evaluate as ev
from training.baselines import DWAPlanner, VFHPlanner

UNTRAINED = Path(__file__).resolve().parents[1] / "drl_local_planner/models/d3qn_untrained.pt"


def record(ret, success, steps, collision, timeout, dw):
    return {
        "return": ret,
        "success": success,
        "steps": steps,
        "collision": collision,
        "timeout": timeout,
        "mean_abs_delta_w": dw,
    }


# --- pure parts ------------------------------------------------------------------------------


def test_mean_abs_delta_w_starts_from_rest():
    assert ev.mean_abs_delta_w([]) == 0.0
    assert ev.mean_abs_delta_w([0.3]) == pytest.approx(0.3)  # 0 -> 0.3
    # |0.5 - 0| + |-0.5 - 0.5| + |-0.5 - -0.5| = 0.5 + 1.0 + 0.0 over 3 steps
    assert ev.mean_abs_delta_w([0.5, -0.5, -0.5]) == pytest.approx(0.5)
    # 0.2 + 0.4 + 0.5 over 3 steps
    assert ev.mean_abs_delta_w([0.2, 0.6, 0.1]) == pytest.approx(1.1 / 3)


def test_summarize_hand_computed_row():
    episodes = [
        record(400.0, True, 20, False, False, 0.1),
        record(-600.0, False, 5, True, False, 0.3),
        record(-100.0, False, 300, False, True, 0.2),
        record(300.0, True, 40, False, False, 0.2),
    ]
    row = ev.summarize("vfh", "static", episodes, noise_std=0.1, transport="ros")
    assert (row.method, row.test_set, row.episodes) == ("vfh", "static", 4)
    assert row.expected_return == pytest.approx(0.0)  # (400 - 600 - 100 + 300) / 4
    assert row.success_rate == pytest.approx(0.5)
    assert row.reach_steps == pytest.approx(30.0)  # successful episodes only: (20 + 40) / 2
    assert row.mean_abs_delta_w == pytest.approx(0.2)
    assert row.collision_rate == pytest.approx(0.25)
    assert row.timeout_rate == pytest.approx(0.25)
    assert (row.noise_std, row.transport) == (0.1, "ros")


def test_summarize_without_successes_and_without_episodes():
    row = ev.summarize("d3qn", "moving", [record(-1500.0, False, 300, False, True, 0.4)])
    assert math.isnan(row.reach_steps)
    # --json writes it as null: strict JSON readers refuse NaN.
    assert json.loads(json.dumps(ev.json_row(row), allow_nan=False))["reach_steps"] is None
    assert row.success_rate == 0.0 and row.timeout_rate == 1.0
    assert row.transport == "inprocess"
    with pytest.raises(ValueError, match="no episodes"):
        ev.summarize("vfh", "static", [])


def test_table_names_the_transport():
    assert ev.format_title("inprocess").startswith("transport: inprocess")
    assert ev.format_title("ros").startswith("transport: ros")
    with pytest.raises(ValueError, match="transport"):
        ev.make_env("static", 0.0, transport="carrier-pigeon")
    with pytest.raises(ValueError, match="transport"):
        ev.evaluate({}, ["static"], 1, 0, [0.0], progress=False, transport="carrier-pigeon")


def test_cli_refuses_what_the_ros_transport_cannot_do(tmp_path, capsys):
    with pytest.raises(SystemExit):
        ev.main(["--baselines", "vfh", "--master-uri", "http://127.0.0.1:11311/"])
    assert "--master-uri is for --transport ros" in capsys.readouterr().err


def test_model_names_default_and_refusals():
    assert ev.model_names([], None, []) == []
    assert ev.model_names(["a.pt"], None, []) == ["d3qn"]
    assert ev.model_names(["a.pt", "b.pt"], None, []) == ["d3qn_1", "d3qn_2"]
    assert ev.model_names(["a.pt", "b.pt"], "clean,noisy", ["vfh"]) == ["clean", "noisy"]
    assert "2 name(s) for 1 MODEL(s)" in ev.model_names(["a.pt"], "x,y", [])
    assert "used twice" in ev.model_names(["a.pt", "b.pt"], "x,x", [])
    assert "vfh used twice" in ev.model_names(["a.pt"], "vfh", ["vfh"])
    assert "non-empty" in ev.model_names(["a.pt"], " ", [])


def test_cli_runs_several_models_on_the_same_tasks(tmp_path, capsys):
    out = tmp_path / "table.json"
    rc = ev.main(
        [
            str(UNTRAINED),
            str(UNTRAINED),
            "--names",
            "first,second",
            "--baselines",
            "none",
            "--sets",
            "static",
            "--episodes",
            "2",
            "--json",
            str(out),
        ]
    )
    assert rc == 0
    rows = json.loads(out.read_text())
    assert [r["method"] for r in rows] == ["first", "second"]
    # One network twice on one seeded task list: the two rows are the same numbers.
    assert {k: v for k, v in rows[0].items() if k != "method"} == {
        k: v for k, v in rows[1].items() if k != "method"
    }
    with pytest.raises(SystemExit):
        ev.main([str(UNTRAINED), "--names", "a,b", "--baselines", "none"])
    assert "--names gives 2 name(s) for 1 MODEL(s)" in capsys.readouterr().err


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


def both_transports(ros_master, methods, sets, episodes, tmp_path):
    """{transport: (rows, records)} for the same seeded tasks."""
    out = {}
    for transport in ev.TRANSPORTS:
        records = {}
        rows = ev.evaluate(
            methods,
            sets,
            episodes,
            seed=100_000,
            noise_levels=[0.0],
            progress=False,
            transport=transport,
            master_uri=ros_master.uri,
            log_dir=tmp_path / transport,
            records=records,
        )
        assert all(row.transport == transport for row in rows)
        out[transport] = (rows, records)
    return out


def assert_agree(out):
    (local_rows, local_records), (ros_rows, ros_records) = out["inprocess"], out["ros"]

    def keys(rows):
        return [(r.method, r.test_set) for r in rows]

    assert keys(local_rows) == keys(ros_rows)
    for local, ros in zip(local_rows, ros_rows):
        # The criterion: success rates within 2 points.
        assert abs(local.success_rate - ros.success_rate) <= 0.02, (local, ros)
    # And in fact the transports are the same computation: every episode ends alike.
    assert local_records.keys() == ros_records.keys()
    for key, local_eps in local_records.items():
        for a, b in zip(local_eps, ros_records[key]):
            outcome = ("seed", "success", "collision", "timeout", "steps")
            assert {k: a[k] for k in outcome} == {k: b[k] for k in outcome}, key
            assert a["return"] == pytest.approx(b["return"], abs=1e-6), key
            assert a["mean_abs_delta_w"] == pytest.approx(b["mean_abs_delta_w"], abs=1e-9), key


@pytest.mark.ros
def test_baselines_agree_through_both_transports(ros_master, rospy_client, tmp_path):
    methods = {
        "vfh": ev.baseline_actor(VFHPlanner()),  # the scan and the laser's pose
        "dwa": ev.baseline_actor(DWAPlanner()),  # the costmap, the pose and the velocity
    }
    out = both_transports(ros_master, methods, ["static", "moving"], 6, tmp_path)
    assert_agree(out)
    rows = out["ros"][0]
    # Not a degenerate comparison: the seeds hold successes and failures alike.
    assert any(r.success_rate > 0 for r in rows) and any(r.success_rate < 1 for r in rows)


@pytest.mark.ros
def test_untrained_model_agrees_through_both_transports(
    ros_master, rospy_client, tmp_path, one_torch_thread
):
    from training.ppo import PPOPolicy, ScanPolicyNet

    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    methods = {
        "d3qn": ev.model_actor(str(UNTRAINED)),
        "ppo": PPOPolicy(ScanPolicyNet()).act,  # the scan history and the goal/velocity vector
    }
    assert_agree(both_transports(ros_master, methods, ["static"], 3, tmp_path))
