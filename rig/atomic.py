"""Crash-safe files: everything that must survive a crash (scene, checkpoint, calibration,
report) is written to a temporary name in the same folder, fsynced, renamed, and the folder is
fsynced, so a reader sees the old file or the new one, never half of one."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO


def fsync_dir(path: str | Path) -> None:
    """Make a rename (or a new entry) in ``path`` durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_durably(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` and fsync it (no rename: for files inside a temporary folder
    that is itself renamed into place)."""
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def tmp_name(path: Path) -> Path:
    """The temporary name beside ``path``: ``.<name>.tmp-<pid>`` (hidden, per process)."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def atomic_write(path: str | Path, content: bytes | Callable[[BinaryIO], None]) -> Path:
    """Replace ``path`` atomically with ``content`` (bytes, or a function writing to the open
    binary file). The temporary file is removed if anything fails."""
    path = Path(path)
    tmp = tmp_name(path)
    try:
        with open(tmp, "wb") as f:
            if callable(content):
                content(f)
            else:
                f.write(content)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    try:
        fsync_dir(path.parent)
    except OSError:  # some file systems cannot fsync a folder; the rename is still atomic
        pass
    return path
