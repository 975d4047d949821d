"""Trainer on a fake vectorised env: learning, determinism, kill and resume, files, CLI."""

from __future__ import annotations

import csv
import dataclasses
import datetime
import os
import runpy
import subprocess

import numpy as np
import pytest
import torch
import yaml

from drl_local_planner.qnetwork import save_checkpoint
from tests.training_fakes import FakeVecEnv, TinyQ, fake_factory, small_config
from training.__main__ import main
from training.trainer import TrainConfig, TrainConfigError, train

torch.set_num_threads(1)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def params(agent):
    return {k: v.clone() for k, v in agent.online.state_dict().items()}


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_learns_the_right_action_and_advances_the_curriculum(tmp_path):
    cfg = small_config(tmp_path / "run", total_steps=2400)
    envs = []

    def factory(num_envs, seed, **kw):
        envs.append(FakeVecEnv(num_envs, seed))
        return envs[-1]

    result = train(cfg, env_factory=factory, network_factory=TinyQ, progress=False)
    obs = {
        "maps": np.zeros((2, 3, 8, 8), np.float32),
        "vector": np.array([[1, 0, 0, 0], [-1, 0, 0, 0]], np.float32),
    }
    q = result.agent.q_values(obs["maps"], obs["vector"])
    assert list(q.argmax(1)) == [0, 1]
    assert q[0, 0] == pytest.approx(1.0, abs=0.3)  # the arrival reward, no bootstrap
    assert float(result.rows[-1]["success_rate"]) > 0.8
    assert result.stage == 1 and envs[0].curricula[-1] == {"num_static_obstacles": 2}
    rows = read_csv(tmp_path / "run" / "progress.csv")
    assert [int(r["step"]) for r in rows] == list(range(100, 2401, 100))
    assert os.path.exists(tmp_path / "run" / "model_final_fp16.pt")
    assert any(n.startswith("events") for n in os.listdir(tmp_path / "run" / "tb"))


def test_two_runs_with_the_same_seed_are_identical(tmp_path):
    a = train(small_config(tmp_path / "a", total_steps=300), env_factory=fake_factory(),
              network_factory=TinyQ, progress=False)  # fmt: skip
    b = train(small_config(tmp_path / "b", total_steps=300), env_factory=fake_factory(),
              network_factory=TinyQ, progress=False)  # fmt: skip
    assert a.losses and a.losses == b.losses
    for k, v in params(a.agent).items():
        assert torch.equal(v, params(b.agent)[k])
    c = train(small_config(tmp_path / "c", total_steps=300, seed=4), env_factory=fake_factory(),
              network_factory=TinyQ, progress=False)  # fmt: skip
    assert c.losses != a.losses


def test_resume_after_a_kill_equals_an_uninterrupted_run(tmp_path):
    whole = train(small_config(tmp_path / "whole"), env_factory=fake_factory(),
                  network_factory=TinyQ, progress=False)  # fmt: skip
    cfg = small_config(tmp_path / "killed")
    with pytest.raises(KeyboardInterrupt):  # dies at step 4 * 80 = 320, after the 200 checkpoint
        train(cfg, env_factory=fake_factory(fail_at_call=80), network_factory=TinyQ,
              progress=False)  # fmt: skip
    assert (tmp_path / "killed" / "checkpoints" / "latest").read_text() == "step_0000000200"
    with pytest.raises(TrainConfigError, match="already holds a run"):
        train(cfg, env_factory=fake_factory(), network_factory=TinyQ, progress=False)
    resumed = train(cfg, resume=True, env_factory=fake_factory(), network_factory=TinyQ,
                    progress=False)  # fmt: skip
    assert resumed.step == whole.step == 600
    assert resumed.losses == whole.losses[-len(resumed.losses) :]
    for k, v in params(whole.agent).items():
        assert torch.equal(v, params(resumed.agent)[k])
    keys = ("step", "episodes", "success_rate", "loss", "mean_q", "stage", "epsilon")
    rows_w = [{k: r[k] for k in keys} for r in read_csv(tmp_path / "whole" / "progress.csv")]
    rows_r = [{k: r[k] for k in keys} for r in read_csv(tmp_path / "killed" / "progress.csv")]
    assert rows_r == rows_w
    # a changed hyper-parameter cannot be resumed into
    changed = small_config(tmp_path / "killed", d3qn={"lr": 1e-2})
    with pytest.raises(TrainConfigError, match=r"config differs.*d3qn"):
        train(changed, resume=True, env_factory=fake_factory(), network_factory=TinyQ,
              progress=False)  # fmt: skip


def test_real_network_checkpoints_load_with_the_planner(tmp_path):
    from drl_local_planner.qnetwork import load_checkpoint

    cfg = small_config(
        tmp_path / "real",
        total_steps=48,
        checkpoint_every=24,
        num_envs=2,
        d3qn={"batch_size": 4, "learning_starts": 16, "train_every": 8},
    )
    result = train(cfg, env_factory=fake_factory(size=60, n_actions=28), progress=False)
    assert result.updates == 4
    ckpt = tmp_path / "real" / "checkpoints" / "step_0000000048"
    _, _, actions, meta = load_checkpoint(ckpt / "model.pt")
    assert len(actions) == 28 and meta["step"] == 48
    assert sorted(os.listdir(tmp_path / "real" / "checkpoints")) == [
        "latest", "step_0000000024", "step_0000000048"
    ]  # fmt: skip
    payload = torch.load(tmp_path / "real" / "model_final_fp16.pt", weights_only=False)
    assert payload["dtype"] == "float16"
    load_checkpoint(tmp_path / "real" / "model_final_fp16.pt")


def test_config_errors_name_the_key(tmp_path, capsys):
    with pytest.raises(TrainConfigError, match=r"unknown training config key.*totl_steps"):
        TrainConfig.from_dict({"totl_steps": 3})
    path = tmp_path / "bad.yaml"
    path.write_text("run_dir: x\nd3qn:\n  gama: 0.9\n")
    assert main(["train", str(path)]) == 2
    assert "unknown d3qn key(s): gama" in capsys.readouterr().err
    for name in ("paper", "cpu", "no_curriculum", "noise", "cpu_finetune"):
        cfg = TrainConfig.from_yaml(os.path.join("training", "configs", f"{name}.yaml"))
        assert cfg.d3qn.batch_size == {"paper": 1024}.get(name, 64)
        assert len(cfg.curriculum.stages) == (1 if name in ("no_curriculum", "cpu_finetune") else 5)


def test_warm_start_takes_weights_and_replay_but_fresh_counters(tmp_path):
    first = train(small_config(tmp_path / "first", total_steps=400), env_factory=fake_factory(),
                  network_factory=TinyQ, progress=False, command=["first"])  # fmt: skip
    folder = str(tmp_path / "first" / "checkpoints" / "step_0000000400")
    # learning_starts 10**6: no update, so the weights must come back exactly as saved
    cfg = small_config(tmp_path / "second", total_steps=40, init_from=folder,
                       d3qn={"learning_starts": 10**6, "lr": 1e-4})  # fmt: skip
    second = train(cfg, env_factory=fake_factory(), network_factory=TinyQ, progress=False,
                   command=["second"])  # fmt: skip
    # what the second network came from, the first run's record included
    state = torch.load(tmp_path / "second" / "checkpoints" / "step_0000000040" / "state.pt",
                       weights_only=False)  # fmt: skip
    assert state["metadata"]["command"] == "first && second"
    assert state["metadata"]["warm_start"]["checkpoint"] == folder
    assert state["metadata"]["warm_start"]["metadata"]["lineage"][0]["steps"] == [0, 400]
    for k, v in params(first.agent).items():
        assert torch.equal(v, params(second.agent)[k])
    assert second.updates == 0 and second.step == 40
    assert second.agent.optimizer.param_groups[0]["lr"] == 1e-4
    assert TrainConfig.from_yaml(tmp_path / "second" / "config.yaml").init_from == folder
    # the replay came along: with learning_starts 0 a warm run can update at its first step
    cfg = small_config(tmp_path / "third", total_steps=8, init_from=folder,
                       d3qn={"learning_starts": 0, "batch_size": 256})  # fmt: skip
    third = train(cfg, env_factory=fake_factory(), network_factory=TinyQ, progress=False)
    assert third.updates == 4  # 8 steps / train_every 2, batches of 256 > the 8 new ones
    with pytest.raises(TrainConfigError, match="not a checkpoint folder"):
        train(small_config(tmp_path / "bad", init_from=str(tmp_path / "first")),
              env_factory=fake_factory(), network_factory=TinyQ, progress=False)  # fmt: skip


def test_validation_exports_the_best_network_and_survives_resume(tmp_path):
    scores = iter([0.2, 0.6, 0.4, 0.7, 0.5, 0.9])  # one per validation, every 100 steps
    seen = []

    def validator(agent, cfg):
        seen.append(params(agent))
        value = next(scores)
        return {"static": value, "moving": value / 2}

    cfg = small_config(tmp_path / "run", eval_every=100)
    with pytest.raises(KeyboardInterrupt):  # dies at step 320: validations at 100, 200, 300
        train(cfg, env_factory=fake_factory(fail_at_call=80), network_factory=TinyQ,
              progress=False, validator=validator)  # fmt: skip
    best = torch.load(tmp_path / "run" / "model_best_fp16.pt", weights_only=False)
    for k, v in seen[1].items():  # step 200 scored best (0.6, 0.3)
        assert torch.equal(best[k], v.half())
    # resume from the 200 checkpoint: the 300 row is cut, the best score (0.45) is restored
    scores = iter([0.4, 0.5, 0.3, 0.45])  # steps 300, 400, 500, 600
    train(cfg, resume=True, env_factory=fake_factory(), network_factory=TinyQ, progress=False,
          validator=validator)  # fmt: skip
    with open(tmp_path / "run" / "eval.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["step", "success_static", "success_moving", "mean", "best"]
    assert [int(r[0]) for r in rows[1:]] == [100, 200, 300, 400, 500, 600]
    assert [float(r[3]) for r in rows[1:]] == pytest.approx([0.15, 0.45, 0.3, 0.375, 0.225, 0.3375])
    assert [r[4] for r in rows[1:]] == ["1", "1", "0", "0", "0", "0"]
    for k, v in seen[1].items():  # nothing beat 0.45 after the resume either
        assert torch.equal(best[k], v.half())


def test_validation_on_the_real_test_sets(tmp_path):
    from training.d3qn import D3QNAgent, D3QNConfig
    from training.trainer import _validate

    torch.manual_seed(0)
    agent = D3QNAgent(D3QNConfig(num_threads=1))
    cfg = small_config(tmp_path / "v", eval_episodes=2, eval_seed=7, env={"max_steps": 20})
    rates = _validate(agent, cfg)
    assert set(rates) == {"static", "moving"} and all(0.0 <= r <= 1.0 for r in rates.values())
    assert rates == _validate(agent, cfg)  # fixed seeds, greedy: the same every time
    assert agent.online.training  # back to training mode
    with pytest.raises(TrainConfigError, match=r"eval_sets: unknown test set.*cluttered"):
        small_config(tmp_path / "x", eval_sets=["cluttered"])


def test_resume_may_change_the_thread_count_only(tmp_path):
    cfg = small_config(tmp_path / "run", total_steps=400)
    with pytest.raises(KeyboardInterrupt):  # dies at step 320, after the 200 checkpoint
        train(cfg, env_factory=fake_factory(fail_at_call=80), network_factory=TinyQ,
              progress=False)  # fmt: skip
    threads = small_config(tmp_path / "run", total_steps=400, d3qn={"num_threads": 2})
    try:
        resumed = train(threads, resume=True, env_factory=fake_factory(), network_factory=TinyQ,
                        progress=False)  # fmt: skip
    finally:
        torch.set_num_threads(1)
    assert resumed.step == 400


def test_beta_follows_its_own_horizon_whatever_total_steps(tmp_path):
    beta_400 = {"per_beta_start": 0.4, "per_beta_steps": 400}
    short_cfg = small_config(tmp_path / "short", total_steps=300, d3qn=beta_400)
    short = train(short_cfg, env_factory=fake_factory(), network_factory=TinyQ, progress=False)
    long = train(small_config(tmp_path / "long", total_steps=600, d3qn=beta_400),
                 env_factory=fake_factory(), network_factory=TinyQ, progress=False)  # fmt: skip
    beta = {int(r["step"]): float(r["beta"]) for r in read_csv(tmp_path / "long" / "progress.csv")}
    assert beta[200] == pytest.approx(0.4 + 0.6 * 200 / 400)
    assert beta[400] == beta[600] == 1.0
    # the same IS weights, so the same updates, in a run of 300 and one of 600 steps
    assert short.losses == long.losses[: len(short.losses)]
    # extending the short run (what --resume --total-steps does) gives the long run exactly
    extended = train(short_cfg, resume=True, total_steps=600, env_factory=fake_factory(),
                     network_factory=TinyQ, progress=False)  # fmt: skip
    assert extended.losses == long.losses[len(short.losses) :]
    for k, v in params(long.agent).items():
        assert torch.equal(v, params(extended.agent)[k])


def test_checkpoints_from_before_per_beta_steps_resume_with_their_total_steps(tmp_path):
    cfg = small_config(tmp_path / "run", total_steps=200, d3qn={"per_beta_steps": 200})
    train(cfg, env_factory=fake_factory(), network_factory=TinyQ, progress=False)
    # an old checkpoint: per_beta_steps null, beta annealed over that run's total_steps
    state_path = tmp_path / "run" / "checkpoints" / "step_0000000200" / "state.pt"
    state = torch.load(state_path, weights_only=False)
    state["config"]["d3qn"]["per_beta_steps"] = None
    torch.save(state, state_path)
    other = small_config(tmp_path / "run", total_steps=400, d3qn={"per_beta_steps": 400})
    with pytest.raises(TrainConfigError, match=r"config differs.*d3qn"):
        train(other, resume=True, env_factory=fake_factory(), network_factory=TinyQ,
              progress=False)  # fmt: skip
    same = small_config(tmp_path / "run", total_steps=400, d3qn={"per_beta_steps": 200})
    assert train(same, resume=True, env_factory=fake_factory(), network_factory=TinyQ,
                 progress=False).step == 400  # fmt: skip


def _git_head():
    out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True)
    return out.stdout.strip() if out.returncode == 0 else None


def test_run_record_lists_every_call_and_exports_say_what_made_them(tmp_path):
    from drl_local_planner.qnetwork import load_checkpoint

    run = tmp_path / "run"
    cfg = small_config(run, total_steps=48, checkpoint_every=24, num_envs=2,
                       d3qn={"batch_size": 4, "learning_starts": 16, "train_every": 8})  # fmt: skip
    heads = {_git_head()}
    with pytest.raises(KeyboardInterrupt):  # dies in its 18th env step: at 34, after checkpoint 24
        train(cfg, env_factory=fake_factory(size=60, n_actions=28, fail_at_call=18),
              progress=False, command=["python", "first call.py"])  # fmt: skip
    train(cfg, resume=True, env_factory=fake_factory(size=60, n_actions=28), progress=False,
          command=["python", "second.py", "--resume"])  # fmt: skip
    heads.add(_git_head())  # another commit may land in between in a shared checkout

    text = (run / "record.yaml").read_text()
    assert text.startswith("# written by training.trainer")
    first, second = yaml.safe_load(text)["invocations"]
    assert first["command"] == "python 'first call.py'"
    assert (first["outcome"], first["start_step"], first["last_checkpoint"], first["end_step"]) == (
        "interrupted", 0, 24, 34
    )  # fmt: skip
    assert (second["outcome"], second["start_step"], second["end_step"]) == ("finished", 24, 48)
    assert first["config"] == second["config"] == cfg.to_dict()
    for call in (first, second):
        assert call["git_commit"] in heads and isinstance(call["git_dirty"], (bool, type(None)))
        assert call["versions"]["torch"] == str(torch.__version__)
        started = datetime.datetime.fromisoformat(call["started"])
        assert datetime.datetime.fromisoformat(call["ended"]) >= started

    _, _, _, meta = load_checkpoint(run / "model_final_fp16.pt")
    assert meta["command"] == "python 'first call.py' && python second.py --resume"
    assert [c["steps"] for c in meta["lineage"]] == [[0, 24], [24, 48]]
    assert meta["config"] == cfg.to_dict() and meta["git_commit"] == second["git_commit"]
    assert meta["step"] == 48 and meta["warm_start"] is None
    _, _, _, meta_24 = load_checkpoint(run / "checkpoints" / "step_0000000024" / "model.pt")
    assert meta_24["command"] == "python 'first call.py'"
    assert [c["steps"] for c in meta_24["lineage"]] == [[0, 24]]

    # ship_model copies that record; nothing of it is typed by hand
    ship = runpy.run_path(os.path.join(REPO, "tools", "ship_model.py"))["main"]
    shipped = tmp_path / "shipped.pt"
    assert ship([str(run / "model_final_fp16.pt"), str(shipped), "--note", "a test"]) == 0
    _, _, _, shipped_meta = load_checkpoint(shipped)
    assert shipped_meta == dict(meta, trained=True, note="a test",
                                source_checkpoint=str(run / "model_final_fp16.pt"))  # fmt: skip
    legacy = tmp_path / "legacy.pt"
    model, obs_cfg, actions, _ = load_checkpoint(shipped, backend="torch")
    save_checkpoint(legacy, model, obs_cfg, actions, {"step": 1, "command": "typed by hand"})
    assert ship([str(legacy), str(tmp_path / "x.pt")]) == 2


@pytest.mark.parametrize(
    "config, where",
    [
        ({"eval_sets": ["static", "posts"]}, r"eval_sets \(posts\)"),
        ({"env": {"sim": {"family": "office"}}}, r"env\.sim"),
        ({"curriculum": {"stages": [{"num_static_obstacles": 2, "family": "posts"}]}}, "stages"),
        # a family mix may not smuggle one in either
        ({"curriculum": {"stages": [{"family": ["clutter", "traps", "office"]}]}}, "'office'"),
    ],
)
def test_held_out_families_are_refused_for_training_and_validation(config, where):
    with pytest.raises(TrainConfigError, match=where + ".*held out of training"):
        TrainConfig.from_dict(config)


def test_cpu_families_config_is_the_mirror_recipe_with_the_family_mix():
    """cpu_families.yaml is compared in RESULTS.md with the mirror runs of cpu.yaml: it must
    differ from them only in the families of the last two stages and in what validation
    runs, so that a change in the results is the family mix's."""
    base = TrainConfig.from_yaml(os.path.join("training", "configs", "cpu.yaml"))
    mix = TrainConfig.from_yaml(os.path.join("training", "configs", "cpu_families.yaml"))
    assert mix.d3qn.mirror == 0.5
    assert dataclasses.replace(mix.d3qn, mirror=base.d3qn.mirror) == base.d3qn
    assert mix.env == base.env and mix.total_steps == base.total_steps
    assert mix.eval_sets == ["static", "moving", "warehouse", "traps"]
    families = [stage.get("family") for stage in mix.curriculum.stages]
    assert families == [None, None, None, ["clutter", "clutter", "warehouse"],
                        ["clutter", "clutter", "warehouse", "traps"]]  # fmt: skip
    for ours, theirs in zip(mix.curriculum.stages, base.curriculum.stages):
        assert {k: v for k, v in ours.items() if k != "family"} == theirs
