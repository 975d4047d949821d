"""tools/results_tables.py: the per-seed table reads every figure from the records."""

from __future__ import annotations

import importlib.util
import json

import pytest

from tests.rosgraph_harness import REPO_ROOT


@pytest.fixture(scope="module")
def tables():
    spec = importlib.util.spec_from_file_location(
        "results_tables", REPO_ROOT / "tools" / "results_tables.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _record(method, successes, episodes=100):
    rows = [
        {
            "method": method,
            "test_set": name,
            "episodes": episodes,
            "success_rate": value,
            "collision_rate": 1.0 - value,
            "stall_rate": 0.0,
            "mean_abs_delta_w": 0.1,
            "noise_std": 0.0,
        }
        for name, value in successes.items()
    ]
    return {"command": ["python", "-m", "training.evaluate"], "code": "abc", "rows": rows}


def test_seed_table_gives_each_seed_and_mean_and_sample_sd(tables, tmp_path, capsys):
    a = tmp_path / "a.json"
    b = tmp_path / "b.json"
    a.write_text(json.dumps(_record("on", {"static": 0.9, "posts": 0.1})))
    b.write_text(json.dumps(_record("mirror_on_seed1", {"static": 0.7, "posts": 0.3})))
    assert tables.main(["--seeds", f"{a}:on", f"{b}:mirror_on_seed1"]) == 0
    out = capsys.readouterr().out
    assert "| static | 100 | success | 0.900 | 0.700 | 0.800 ± 0.141 |" in out
    assert "| posts | 100 | success | 0.100 | 0.300 | 0.200 ± 0.141 |" in out
    # the mean of the sets, per seed first: 0.5 and 0.5
    assert "| mean of 2 sets | - | success | 0.500 | 0.500 | 0.500 ± 0.000 |" in out


def test_seed_table_names_a_missing_method_and_unequal_task_counts(tables, tmp_path, capsys):
    a = tmp_path / "a.json"
    b = tmp_path / "b.json"
    a.write_text(json.dumps(_record("on", {"static": 0.9})))
    b.write_text(json.dumps(_record("on", {"static": 0.7}, episodes=50)))
    with pytest.raises(SystemExit):
        tables.main(["--seeds", f"{a}:off", f"{b}:on"])
    assert "no rows of method 'off'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        tables.main(["--seeds", f"{a}:on", f"{b}:on"])
    assert "different task counts" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        tables.main(["--seeds", str(a), f"{b}:on"])
    assert "is not PATH:METHOD" in capsys.readouterr().err
