"""training.plots: one run's indicator curves, several runs over each other."""

from __future__ import annotations

import csv
import json

import pytest
from PIL import Image

from training.plots import main, parse_rename, read_sweeps
from training.trainer import LOG_COLUMNS


def write_run(folder, success):
    folder.mkdir()
    with open(folder / "progress.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, LOG_COLUMNS)
        writer.writeheader()
        for i, rate in enumerate(success):
            row = dict.fromkeys(LOG_COLUMNS, 0.0)
            row.update(step=2000 * (i + 1), success_rate=rate, collision_rate=1 - rate)
            writer.writerow(row)
    return folder


def test_one_run_and_a_comparison_are_drawn(tmp_path, capsys):
    a = write_run(tmp_path / "a", [0.0, 0.2, 0.5])
    b = write_run(tmp_path / "b", [0.1, 0.1, 0.1])
    assert main([str(a)]) == 0
    assert (a / "training.png").stat().st_size > 10_000
    out = tmp_path / "both.png"
    assert main([str(a), str(b), "--labels", "x,y", "--until", "4000", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for folder, means in ((a, [0.2, 0.6]), (b, [0.3, 0.1])):
        (folder / "eval.csv").write_text(
            "step,success_static,success_moving,mean,best\n"
            + "".join(f"{2000 * (i + 1)},{m},{m},{m},{int(i == 0)}\n" for i, m in enumerate(means))
        )
    with_validation = tmp_path / "with_validation.png"
    assert main([str(a), str(b), "--out", str(with_validation)]) == 0
    # A fourth panel (validation success) makes a taller figure than the three-panel one.
    assert Image.open(with_validation).size[1] > Image.open(out).size[1]
    with pytest.raises(SystemExit):
        main([str(a), str(b), "--labels", "x", "--out", str(out)])
    assert "1 labels for 2 runs" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(a), str(tmp_path / "missing"), "--out", str(out)])
    assert "missing/progress.csv not found" in capsys.readouterr().err


def write_table(path, rows):
    path.write_text(json.dumps([dict(ROW, **r) for r in rows]))
    return path


ROW = {
    "method": "d3qn",
    "test_set": "static",
    "episodes": 10,
    "expected_return": 0.0,
    "success_rate": 0.5,
    "reach_steps": 40.0,
    "mean_abs_delta_w": 0.1,
    "collision_rate": 0.1,
    "timeout_rate": 0.4,
    "noise_std": 0.0,
    "transport": "inprocess",
}


def test_noise_sweeps_of_several_tables_are_drawn_in_one_figure(tmp_path, capsys):
    old = write_table(
        tmp_path / "old.json", [{"noise_std": 0.0}, {"noise_std": 0.1, "success_rate": 0.4}]
    )
    same = write_table(tmp_path / "same.json", [{"noise_std": 0.0}])
    new = write_table(
        tmp_path / "new.json", [{"method": "noisy"}, {"method": "noisy", "noise_std": 0.1}]
    )
    out = tmp_path / "sweep.png"
    # Two tables with a d3qn row at noise 0: one (method, set, noise) twice is refused ...
    with pytest.raises(SystemExit):
        main(["--sweep", str(old), str(same), "--out", str(out)])
    assert "d3qn on static at noise 0.0 is also in" in capsys.readouterr().err
    # ... a newer table with its own --names joins an older one, renamed for the legend.
    rows = read_sweeps([old, new], parse_rename("d3qn=shipped"))
    assert sorted((r.method, r.noise_std, r.success_rate) for r in rows) == [
        ("noisy", 0.0, 0.5),
        ("noisy", 0.1, 0.5),
        ("shipped", 0.0, 0.5),
        ("shipped", 0.1, 0.4),
    ]
    assert main(["--sweep", str(old), str(new), "--rename", "d3qn=shipped", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="'x' is not OLD=NEW"):
        parse_rename("x")
    bad = tmp_path / "bad.json"
    bad.write_text('{"method": "d3qn"}')
    with pytest.raises(SystemExit):
        main(["--sweep", str(bad), "--out", str(out)])
    assert "expected a list of rows" in capsys.readouterr().err
