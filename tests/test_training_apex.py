"""Ape-X training on Ray (training.apex) against the single-process trainer it reuses.

One local Ray for the module (2 CPUs, a small object store); the actors are real processes
running the fake env of tests/training_fakes.py.
"""

from __future__ import annotations

import csv
import functools
import os
import signal
import time

import numpy as np
import pytest
import torch
import yaml

from tests.training_fakes import TinyQ, fake_factory, small_config
from training.__main__ import main
from training.apex import ApexConfig, ApexRun, _connect, apex_epsilons
from training.trainer import TrainConfig, TrainConfigError, TrainingRun, train

torch.set_num_threads(1)

LOCK_STEP = {"num_actors": 1, "chunk_steps": 1, "weight_sync_every": 1, "max_update_lag": 0}


@pytest.fixture(scope="module")
def local_ray():
    import ray

    started = _connect(ApexConfig(num_cpus=2, object_store_memory=96 * 2**20))
    yield
    if started:
        ray.shutdown()


@pytest.fixture
def received(monkeypatch):
    """Every (first_env, Steps) the learner receives, in order (both trainers)."""
    seen = []
    original = TrainingRun.receive

    def receive(self, steps, episodes, first_env=0):
        seen.append((first_env, steps))
        original(self, steps, episodes, first_env)

    monkeypatch.setattr(TrainingRun, "receive", receive)
    return seen


def env_streams(seen, num_envs):
    """Per env, each Steps field of all its transitions in the order they came."""
    streams = {}
    for env in range(num_envs):
        parts = [
            s.of_env(env - first) for first, s in seen if first <= env < first + s.actions.shape[1]
        ]
        streams[env] = {
            name: np.concatenate([getattr(p, name) for p in parts]) for name in parts[0]._fields
        }
    return streams


def params(agent):
    return {k: v.detach().clone() for k, v in agent.online.state_dict().items()}


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_one_lock_step_actor_is_the_reference_trainer_step_for_step(tmp_path, local_ray, received):
    reference = train(small_config(tmp_path / "ref"), env_factory=fake_factory(),
                      network_factory=TinyQ, progress=False)  # fmt: skip
    ref_streams = env_streams(received, 4)
    received.clear()
    apex = train(small_config(tmp_path / "apex", ray=LOCK_STEP), env_factory=fake_factory(),
                 network_factory=TinyQ, progress=False)  # fmt: skip
    apex_streams = env_streams(received, 4)
    # the same transitions, the same updates, the same network
    for env in range(4):
        assert len(apex_streams[env]["actions"]) == 150
        for name, values in ref_streams[env].items():
            np.testing.assert_array_equal(apex_streams[env][name], values, err_msg=f"{env} {name}")
    assert apex.step == reference.step == 600 and apex.episodes == reference.episodes
    assert apex.losses and apex.losses == reference.losses
    for k, v in params(reference.agent).items():
        assert torch.equal(v, params(apex.agent)[k])
    keys = ("step", "episodes", "success_rate", "epsilon", "stage", "updates", "loss")
    rows = [[r[k] for k in keys] for r in read_csv(tmp_path / "ref" / "progress.csv")]
    assert rows == [[r[k] for k in keys] for r in read_csv(tmp_path / "apex" / "progress.csv")]


def test_one_overlapping_actor_gives_the_reference_transitions_until_the_weights_change(
    tmp_path, local_ray, received
):
    train(small_config(tmp_path / "ref"), env_factory=fake_factory(), network_factory=TinyQ,
          progress=False)  # fmt: skip
    ref_streams = env_streams(received, 4)
    received.clear()
    cfg = small_config(tmp_path / "apex", ray={"num_actors": 1, "chunk_steps": 5})
    apex = train(cfg, env_factory=fake_factory(), network_factory=TinyQ, progress=False)
    apex_streams = env_streams(received, 4)
    assert [s.actions.shape for _, s in received[:2]] == [(5, 4), (5, 4)]
    # before learning_starts (100 transitions, 25 per env) both act with the initial network
    for env in range(4):
        for name, values in ref_streams[env].items():
            np.testing.assert_array_equal(apex_streams[env][name][:25], values[:25], err_msg=name)
    assert apex.step == 600 and apex.updates == 252  # as many as the reference makes
    assert (tmp_path / "apex" / "model_final_fp16.pt").exists()


class KillActorZero(ApexRun):
    """Kills actor 0's process (SIGKILL) once, right after handing it a task, past step 200
    and while it has transitions of an unfinished episode in the replay; then waits until
    Ray has restarted it, so that the rest of the run has both actors."""

    def _begin_envs(self):
        super()._begin_envs()
        import ray

        self.pids = ray.get([slot.handle.pid.remote() for slot in self.slots])
        self.killed_pid = None
        self.lost = []

    def _actor0_open(self):
        open_slots = self.replay.open_slot[: self.envs_per_actor]
        return int(sum(self.replay.step_in_episode[s] for s in open_slots if s >= 0))

    def _dispatch(self, lag):
        import ray
        from ray.exceptions import ActorUnavailableError

        super()._dispatch(lag)
        slot = self.slots[0]
        if self.killed_pid is None and self.step >= 200 and self._actor0_open() > 0:
            self.killed_pid = self.pids[0]
            os.kill(self.killed_pid, signal.SIGKILL)
            ray.wait([slot.task], timeout=60)  # until Ray reports the task lost
            for _ in range(600):
                try:
                    self.restarted_pid = ray.get(slot.handle.pid.remote())
                    break
                except ActorUnavailableError:
                    time.sleep(0.1)

    def _lost_task(self, slot, reason):
        self.lost.append((slot.index, self._actor0_open(), reason))
        super()._lost_task(slot, reason)


def half_episodes(replay):
    """Stored transitions whose episode neither ends in the replay nor is its env's open one."""
    seg = replay.slots_per_env
    broken = []
    for slot in np.flatnonzero(replay.valid):
        env, cur = slot // seg, slot
        while not (replay.terminated[cur] or replay.truncated[cur]):
            nxt = env * seg + (cur % seg + 1) % seg
            if nxt == replay.open_slot[env]:
                break
            if not (
                replay.valid[nxt] and replay.step_in_episode[nxt] == replay.step_in_episode[cur] + 1
            ):
                broken.append(int(slot))
                break
            cur = nxt
    return broken


def test_a_killed_actor_is_restarted_and_its_unfinished_episodes_are_dropped(tmp_path, local_ray):
    # 28 actions, one of them right: episodes mostly run to their 20-step limit
    cfg = small_config(tmp_path / "run", total_steps=800, num_envs=4,
                       ray={"num_actors": 2, "chunk_steps": 4})  # fmt: skip
    run = KillActorZero(cfg, resume=False, env_factory=fake_factory(n_actions=28, limit=20),
                        network_factory=functools.partial(TinyQ, 28), validator=None,
                        progress=False, command="test")  # fmt: skip
    result = run.run()
    assert run.killed_pid is not None and run.restarted_pid != run.killed_pid
    # one task lost: the one in flight at the kill, or (if that one had just finished) the
    # next, which found a new process with no episodes to go on with
    [(index, open_at_loss, _)] = run.lost
    assert index == 0 and open_at_loss > 0 and run.dropped_transitions == open_at_loss
    assert half_episodes(run.replay) == []
    # the restarted actor began new episodes (its results name the new process), and the
    # run went on to the end
    entry = yaml.safe_load((tmp_path / "run" / "record.yaml").read_text())["invocations"][-1]
    assert entry["actor_restarts"] == [1, 0] and entry["outcome"] == "finished"
    assert entry["dropped_transitions"] == run.dropped_transitions and entry["lost_tasks"] == 1
    assert result.step == 800
    assert len(run.replay) == 800 - run.dropped_transitions  # 2000 slots: none overwritten


def test_resume_goes_on_where_the_checkpoint_was_and_refuses_a_changed_actor_count(
    tmp_path, local_ray
):
    ray_block = {"num_actors": 2, "chunk_steps": 4}
    cfg = small_config(tmp_path / "run", total_steps=400, ray=ray_block)
    first = train(cfg, env_factory=fake_factory(), network_factory=TinyQ, progress=False)
    assert first.step == 400
    # where it runs may change on resume, what it computes may not
    moved = small_config(tmp_path / "run", total_steps=800, ray={**ray_block, "max_restarts": 3})
    resumed = train(moved, resume=True, env_factory=fake_factory(), network_factory=TinyQ,
                    progress=False)  # fmt: skip
    assert resumed.step == 800 and resumed.updates > first.updates
    steps = [int(r["step"]) for r in read_csv(tmp_path / "run" / "progress.csv")]
    assert 400 in steps and steps[-1] == 800  # one row per 100 crossed, by tasks of 16
    assert [step // 100 for step in steps] == list(range(1, 9))
    other = small_config(tmp_path / "run", total_steps=900, ray={**ray_block, "num_actors": 3})
    with pytest.raises(TrainConfigError, match=r"config differs.*ray"):
        train(other, resume=True, env_factory=fake_factory(), network_factory=TinyQ, progress=False)


def test_ray_config_is_checked_and_the_cli_flags_reach_it(tmp_path, capsys):
    with pytest.raises(ValueError, match=r"ray\.num_actrs"):
        TrainConfig.from_dict({"ray": {"num_actrs": 2}})
    with pytest.raises(ValueError, match=r"ray\.num_actors: must be >= 1"):
        TrainConfig.from_dict({"ray": {"num_actors": 0}})
    cfg = TrainConfig.from_dict({"ray": {"num_actors": 3, "max_update_lag": None}})
    assert isinstance(cfg.ray, ApexConfig) and cfg.to_dict()["ray"]["num_actors"] == 3
    assert TrainConfig.from_dict({}).to_dict()["ray"] is None
    np.testing.assert_allclose(apex_epsilons(3), [0.4, 0.4**4.5, 0.4**8])
    assert apex_epsilons(1) == [0.4]
    plain = tmp_path / "plain.yaml"
    plain.write_text(f"run_dir: {tmp_path / 'run'}\n")
    assert main(["train", str(plain), "--ray-address", "auto"]) == 2
    assert "--ray-address needs a ray: block" in capsys.readouterr().err
    assert main(["train", str(plain), "--set", "ray.num_actrs=2"]) == 2
    assert "ray.num_actrs" in capsys.readouterr().err
    assert main(["train", str(plain), "--set", "seed"]) == 2
    assert "expected KEY=VALUE" in capsys.readouterr().err
