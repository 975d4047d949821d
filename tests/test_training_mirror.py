"""Left-right mirror augmentation (training.mirror): a mirrored observation is the observation
of the mirrored world; actions, batches and the trainer's use of it."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from drl_local_planner.actions import ActionTable
from drl_local_planner.observation import ObservationBuilder, ObservationConfig
from tests.training_fakes import TinyQ, fake_factory, small_config
from training.d3qn import D3QNConfig, D3QNConfigError
from training.mirror import LeftRightMirror, MirrorError
from training.replay import Batch, PrioritizedReplay, quantize
from training.trainer import TrainConfig, TrainConfigError, train

torch.set_num_threads(1)


def _world(seed: int) -> np.ndarray:
    """A random costmap (-1 unknown, 0..100) with 101 rows: flipping the rows mirrors it about
    the centre of row 50, y = 5.05 m at 0.1 m and origin 0, where the robot stands."""
    rng = np.random.default_rng(seed)
    grid = rng.integers(0, 101, size=(101, 101)).astype(np.int8)
    grid[rng.random(grid.shape) < 0.1] = -1
    grid[55:60, 60:64] = 100  # a block ahead on the left
    return grid


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_mirrored_observation_is_the_observation_of_the_mirrored_world(seed):
    cfg = ObservationConfig()
    mirror = LeftRightMirror(ActionTable(), cfg)
    grid = _world(seed)
    pose = (5.05, 5.05, 0.0)
    path = np.array([[5.05, 5.05], [6.0, 5.6], [7.5, 6.4], [9.0, 7.0]])
    seen = ObservationBuilder(cfg).build(grid, 0.1, (0.0, 0.0), pose, path, (0.3, 0.45))
    mirrored_path = path * [1.0, -1.0] + [0.0, 10.1]  # y -> 10.1 - y
    other = ObservationBuilder(cfg).build(
        grid[::-1].copy(), 0.1, (0.0, 0.0), pose, mirrored_path, (0.3, -0.45)
    )
    flipped = mirror.maps(seen.maps)
    # Every column with a source inside the window is the mirrored world's, exactly.
    np.testing.assert_array_equal(flipped[..., 1:], other.maps[..., 1:])
    # The far-left column mirrors what lies beyond the window's right edge: unknown.
    assert np.all(flipped[..., 0] == cfg.unknown_value)
    assert not np.array_equal(seen.maps, other.maps)  # the test world is not symmetric
    np.testing.assert_allclose(mirror.vector(seen.vector), other.vector, atol=1e-5)
    assert seen.vector[1] > 0.3 and seen.vector[3] == pytest.approx(0.45)


def test_actions_mirror_to_the_same_speed_turning_the_other_way():
    table = ActionTable()
    mirror = LeftRightMirror(table, ObservationConfig())
    for index in range(table.n_actions):
        v, w = table.command(index)
        assert table.command(int(mirror.actions(np.array([index]))[0])) == (v, -w)
    assert mirror.actions(np.array([0, 3, 27])).tolist() == [6, 3, 21]
    np.testing.assert_array_equal(mirror.actions(mirror.actions(np.arange(28))), np.arange(28))


def test_an_asymmetric_table_or_footprint_is_refused_naming_it():
    with pytest.raises(MirrorError, match=r"w=0.5 has no -w"):
        LeftRightMirror(ActionTable(w_values=[-0.3, 0.0, 0.3, 0.5]), ObservationConfig())
    lopsided = ObservationConfig(footprint=[[0.3, 0.2], [-0.2, 0.2], [-0.2, -0.1], [0.3, -0.1]])
    with pytest.raises(MirrorError, match="not symmetric about the robot's x axis"):
        LeftRightMirror(ActionTable(), lopsided)
    square = ObservationConfig(footprint=[[0.2, 0.2], [-0.2, 0.2], [-0.2, -0.2], [0.2, -0.2]])
    LeftRightMirror(ActionTable(), square)


def _batch(rng, uint8: bool) -> Batch:
    maps = rng.random((5, 3, 60, 60)).astype(np.float32)
    next_maps = rng.random((5, 3, 60, 60)).astype(np.float32)
    if uint8:
        maps, next_maps = quantize(maps), quantize(next_maps)
    return Batch(
        maps=maps,
        vector=rng.normal(size=(5, 4)).astype(np.float32),
        actions=rng.integers(0, 28, size=5),
        rewards=rng.normal(size=5).astype(np.float32),
        next_maps=next_maps,
        next_vector=rng.normal(size=(5, 4)).astype(np.float32),
        terminated=np.array([0, 1, 0, 0, 1], bool),
        truncated=np.zeros(5, bool),
        weights=rng.random(5).astype(np.float32),
        indices=np.arange(5) * 7,
        discounts=np.full(5, 0.97, np.float32),
    )


@pytest.mark.parametrize("uint8", [False, True])
def test_a_batch_mirrors_the_chosen_rows_only(uint8):
    cfg = ObservationConfig(unknown_value=0.2)
    mirror = LeftRightMirror(ActionTable(), cfg)
    batch = _batch(np.random.default_rng(3), uint8)
    original = copy.deepcopy(batch)
    rows = np.array([True, False, True, False, False])
    out = mirror.batch(batch, rows)
    for name in ("rewards", "terminated", "truncated", "weights", "indices", "discounts"):
        np.testing.assert_array_equal(getattr(out, name), getattr(batch, name))
    for name in batch._fields:  # the sampled batch itself is left as it was
        np.testing.assert_array_equal(getattr(batch, name), getattr(original, name))
    for name in ("maps", "next_maps"):
        got, was = getattr(out, name), getattr(batch, name)
        np.testing.assert_array_equal(got[~rows], was[~rows])
        np.testing.assert_array_equal(got[rows][..., 1:], was[rows][..., :0:-1])
        fill = quantize(np.float32(0.2)) if uint8 else np.float32(0.2)
        assert got.dtype == was.dtype and np.all(got[rows][..., 0] == fill)
    np.testing.assert_array_equal(out.vector[rows], batch.vector[rows] * [1, -1, 1, -1])
    np.testing.assert_array_equal(out.vector[~rows], batch.vector[~rows])
    np.testing.assert_array_equal(out.actions[rows], mirror.actions(batch.actions[rows]))
    np.testing.assert_array_equal(out.actions[~rows], batch.actions[~rows])
    # augment: round(fraction * B) rows, drawn by the generator
    augmented = mirror.augment(batch, 0.4, np.random.default_rng(0))
    changed = (augmented.vector != batch.vector).any(axis=1)
    assert changed.sum() == 2
    assert mirror.augment(batch, 0.0, np.random.default_rng(0)) is batch


def test_the_fraction_is_checked():
    D3QNConfig(mirror=0.5)
    for bad in (-0.1, 1.5, float("nan"), "half"):
        with pytest.raises(D3QNConfigError, match="mirror"):
            D3QNConfig(mirror=bad)


def test_the_trainer_refuses_a_mirror_of_envs_whose_maps_are_not_the_observation_s(tmp_path):
    cfg = small_config(tmp_path / "run", total_steps=100, d3qn={"mirror": 0.5})  # 8 x 8 maps
    with pytest.raises(TrainConfigError, match=r"d3qn mirror: the envs' maps are \(8, 8\)"):
        train(cfg, env_factory=fake_factory(), network_factory=TinyQ, progress=False)


def test_the_trainer_updates_on_mirrored_batches_of_the_real_env(tmp_path, monkeypatch):
    """With mirror 1.0 every update sees the sampled minibatch mirrored, row for row."""
    cfg = TrainConfig.from_dict(
        {
            "run_dir": str(tmp_path / "run"),
            "total_steps": 48,
            "num_envs": 2,
            "seed": 3,
            "checkpoint_every": 1000,
            "log_every": 16,
            "d3qn": {"batch_size": 8, "replay_capacity": 500, "learning_starts": 16,
                     "train_every": 8, "target_sync_every": 4, "epsilon_decay_steps": 100,
                     "per_beta_steps": 100, "mirror": 1.0},
            "curriculum": {"stages": [{"num_static_obstacles": 2, "num_moving_obstacles": 0,
                                       "min_goal_distance": 1.0, "max_goal_distance": 2.0}]},
            "env": {"max_steps": 20},
        }
    )  # fmt: skip
    sampled, updated = [], []
    real_sample = PrioritizedReplay.sample

    def sample(self, *args, **kwargs):
        sampled.append(real_sample(self, *args, **kwargs))
        return sampled[-1]

    def update(self, batch):
        updated.append(batch)
        return {"loss": 0.0, "mean_q": 0.0, "td_abs_mean": 0.0, "td_errors": np.zeros(8)}

    monkeypatch.setattr(PrioritizedReplay, "sample", sample)
    monkeypatch.setattr("training.d3qn.D3QNAgent.update", update)
    train(cfg, progress=False)
    assert len(updated) == len(sampled) >= 3
    mirror = LeftRightMirror(ActionTable(), ObservationConfig())
    for before, after in zip(sampled, updated):
        expected = mirror.batch(before, np.ones(8, bool))
        for name in before._fields:
            np.testing.assert_array_equal(getattr(after, name), getattr(expected, name))


def test_a_run_from_before_the_mirror_resumes_and_a_changed_mirror_does_not(tmp_path):
    from training.trainer import _check_resumable

    cfg = small_config(tmp_path / "run")
    saved = cfg.to_dict()
    del saved["d3qn"]["mirror"]  # a checkpoint written before the key
    _check_resumable(cfg, copy.deepcopy(saved))
    changed = small_config(tmp_path / "run", d3qn={"mirror": 0.5})
    with pytest.raises(TrainConfigError, match="config differs from the checkpoint's in d3qn"):
        _check_resumable(changed, copy.deepcopy(saved))
