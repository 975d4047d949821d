"""training.plots: one run's indicator curves, several runs over each other."""

from __future__ import annotations

import csv

import pytest

from training.plots import main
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
    with pytest.raises(SystemExit):
        main([str(a), str(b), "--labels", "x", "--out", str(out)])
    assert "1 labels for 2 runs" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(a), str(tmp_path / "missing"), "--out", str(out)])
    assert "missing/progress.csv not found" in capsys.readouterr().err
