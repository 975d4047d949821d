"""tools/gpu_train.sh's CPU dry run: Ray actors, a learner, files in $OUT, about 30 s."""

from __future__ import annotations

import csv
import os
import subprocess

import yaml

from drl_local_planner.qnetwork import load_checkpoint

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_dry_run_trains_on_the_cpu_and_writes_progress_checkpoint_and_evaluation(tmp_path):
    out = tmp_path / "out"
    env = dict(os.environ, OUT=str(out), CUDA_VISIBLE_DEVICES="")
    proc = subprocess.run(["bash", "tools/gpu_train.sh", "--dry-run"], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=240)  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    with open(out / "progress.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) >= 2 and int(rows[-1]["updates"]) > 0
    entry = yaml.safe_load((out / "record.yaml").read_text())["invocations"][-1]
    assert entry["outcome"] == "time limit" and entry["config"]["ray"]["num_actors"] == 2
    assert "--dry-run" not in entry["command"] and "ray.num_actors=2" in entry["command"]
    latest = (out / "run" / "checkpoints" / "latest").read_text()
    assert (out / "run" / "checkpoints" / latest / "replay.npz").exists()  # resumable
    _, _, actions, meta = load_checkpoint(out / "model.pt")
    assert len(actions) == 28 and meta["step"] == int(rows[-1]["step"])
    summary = (out / "summary.txt").read_text()
    assert "env steps/s" in summary and "greedy d3qn on static" in summary
    assert (out / "eval.json").exists()
