"""Atomic file writes: a reader (or a crash) sees the old file or the new one, never half.

The data goes to a temporary file in the target's own folder (so the final rename stays on
one file system), is flushed and fsync'ed, and then ``os.replace`` puts it in place in one
step. Checkpoints, replay buffers, run records and evaluation tables all use it: a training
run killed mid-save must leave the previous checkpoint loadable.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from typing import BinaryIO, Iterator, Union

__all__ = ["atomic_open", "atomic_write_bytes", "atomic_write_text"]

PathLike = Union[str, os.PathLike]


def _new_file_mode(path: str) -> int:
    """The permissions the file would get from a plain open(): kept if it exists."""
    try:
        return os.stat(path).st_mode & 0o7777
    except OSError:
        pass
    # mkstemp creates 0600; open() would give 0666 minus the umask, which can only be read
    # by setting it (and at once setting it back).
    umask = os.umask(0o022)
    os.umask(umask)
    return 0o666 & ~umask


@contextlib.contextmanager
def atomic_open(path: PathLike) -> Iterator[BinaryIO]:
    """``with atomic_open(path) as f: f.write(...)``: `path` is replaced when the block ends.

    For writers that stream into a file object (``torch.save(obj, f)``, ``np.savez(f, ...)``)
    without holding the whole file in memory. If the block raises, `path` is untouched and
    the temporary file is removed.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _new_file_mode(path))
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_folder(folder)


def _fsync_folder(folder: str) -> None:
    # Makes the rename itself durable across a power cut; not every file system allows it.
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def atomic_write_bytes(path: PathLike, data: bytes) -> None:
    """Replace `path` with `data` atomically."""
    with atomic_open(path) as f:
        f.write(data)


def atomic_write_text(path: PathLike, text: str, encoding: str = "utf-8") -> None:
    """Replace `path` with `text` atomically."""
    atomic_write_bytes(path, text.encode(encoding))
