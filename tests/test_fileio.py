"""Atomic writes: the old file or the new one, never half of either, and no temp file left."""

from __future__ import annotations

import os
import stat

import pytest

from drl_local_planner.fileio import atomic_open, atomic_write_bytes, atomic_write_text


def test_writes_a_new_file_with_plain_open_permissions(tmp_path):
    path = tmp_path / "record.json"
    atomic_write_text(path, "{}\n")
    assert path.read_text() == "{}\n"
    assert os.listdir(tmp_path) == ["record.json"]
    umask = os.umask(0o022)
    os.umask(umask)
    # Not mkstemp's 0600: another user's planner node must be able to read a shipped model.
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask


def test_replaces_an_existing_file_and_keeps_its_permissions(tmp_path):
    path = tmp_path / "model.pt"
    path.write_bytes(b"old")
    path.chmod(0o640)
    atomic_write_bytes(path, b"new contents")
    assert path.read_bytes() == b"new contents"
    assert stat.S_IMODE(path.stat().st_mode) == 0o640


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temp_file(tmp_path):
    path = tmp_path / "replay.npz"
    path.write_bytes(b"old")
    with pytest.raises(OSError, match="disk full"), atomic_open(path) as f:
        f.write(b"half a file")
        raise OSError("disk full")
    assert path.read_bytes() == b"old"
    assert os.listdir(tmp_path) == ["replay.npz"]


def test_streaming_writer(tmp_path):
    path = tmp_path / "table.txt"
    with atomic_open(str(path)) as f:
        for i in range(3):
            f.write(f"{i}\n".encode())
        # Nothing is in place until the block ends.
        assert not path.exists()
    assert path.read_text() == "0\n1\n2\n"
