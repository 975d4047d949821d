"""training.demonstrations: the large-margin loss by hand, snapping, collection through the
deployed path, and a few pretraining updates that write their records."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from drl_local_planner.actions import ActionTable
from training import demonstrations as demo


def test_large_margin_loss_by_hand():
    q = torch.tensor([[1.0, 3.0, 2.0], [5.0, 0.0, 4.5]])
    expert = torch.tensor([1, 0])
    # row 0: max(1 + 0.8, 3 + 0, 2 + 0.8) - 3 = 0; row 1: max(5, 0.8, 5.3) - 5 = 0.3
    loss = demo.large_margin_loss(q, expert, 0.8)
    assert loss.tolist() == pytest.approx([0.0, 0.3])
    # the expert's action ahead by less than the margin still costs
    assert demo.large_margin_loss(torch.tensor([[1.0, 1.5]]), torch.tensor([1]), 1.0).item() == (
        pytest.approx(0.5)
    )


def test_nearest_action_snaps_continuous_commands_onto_the_table():
    table = ActionTable()
    assert table.command(table.nearest(0.55, 0.1)) == (0.6, 0.0)
    assert table.command(table.nearest(0.0, 0.0)) == (0.0, 0.0)
    assert table.command(table.nearest(0.33, -0.8)) == (0.4, -0.9)


def test_held_out_families_are_refused():
    with pytest.raises(ValueError, match="'posts' is held out of training"):
        demo.collect(1, scenario={"family": "posts"}, progress=False)


def test_collection_stores_every_expert_transition_and_pretraining_writes_its_records(tmp_path):
    scenario = {**demo.LAST_STAGE, "num_static_obstacles": 4, "num_moving_obstacles": 0}
    out = demo.collect(3, seed=7, scenario=scenario, progress=False)
    replay, records = out["replay"], out["records"]
    assert len(records) == 3
    assert len(replay) == sum(r["steps"] for r in records)
    table = ActionTable().as_array()
    assert np.all(replay.actions[replay.valid] < len(table))
    path = tmp_path / "demos.npz"
    replay.save(path)
    cfg = demo.DemoConfig(
        run_dir=str(tmp_path / "run"), updates=4, batch_size=8, eval_every=0, bf16=False
    )
    demo.train(replay, cfg, command=["test"])
    run = tmp_path / "run"
    assert (run / "model_last.pt").is_file()
    assert json.loads((run / "record.json").read_text())["demo_transitions"] == len(replay)
    from drl_local_planner.checkpoint import load_checkpoint

    _, _, _, meta = load_checkpoint(str(run / "model_last.pt"), "numpy")
    assert meta["update"] == 4 and meta["command"] == "test"
