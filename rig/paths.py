"""Output paths checked before the work that fills them: one-line errors, nothing created.

A command that writes a file or a folder at its end (``infer -o``, ``eval --json``, a checkpoint
folder, a Rerun recording) calls one of these first, so that a path that cannot be written is
refused before minutes of inference or training, and nothing is left behind by the check.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from rig.errors import DataError


def _first_existing(p: Path) -> Path:
    """``p`` or its nearest existing ancestor (``.`` for a relative path with none)."""
    p = Path(os.path.abspath(p))
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _check_parent(p: Path, what: str) -> None:
    anc = _first_existing(p.parent)
    if not anc.is_dir():
        raise DataError(f"{what} {str(p)!r}: {str(anc)!r} is a file, not a folder; choose another path")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise DataError(f"{what} {str(p)!r}: folder {str(anc)!r} is not writable; fix its permissions "
                        "or choose another path")
    _probe(anc, p, what)


def _probe(folder: Path, p: Path, what: str) -> None:
    """Create and remove one empty file in ``folder``: permission bits do not tell everything
    (root may write anywhere by them, yet nothing can be created under ``/proc``, a read-only
    mount or a full quota), and the run would only find out at its first write."""
    try:
        fd, name = tempfile.mkstemp(prefix=".rigd-probe-", dir=folder)
    except OSError as e:
        raise DataError(f"{what} {str(p)!r}: expected a place where files can be created, but "
                        f"creating one in {str(folder)!r} failed ({e.strerror or e}); choose "
                        "another path") from None
    os.close(fd)
    os.unlink(name)


def check_output_dir(path: str | Path, what: str) -> Path:
    """A folder that will be created (or filled) later: refuse a file there, or a place that
    cannot be written. ``what`` names the option (``-o``, ``--checkpoint-dir``)."""
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise DataError(f"{what} {str(p)!r} is a file, not a folder; choose a folder path")
        if not os.access(p, os.W_OK | os.X_OK):
            raise DataError(f"{what} {str(p)!r} is not writable; fix its permissions or choose "
                            "another folder")
        _probe(p, p, what)
        return p
    _check_parent(p, what)
    return p


def check_output_file(path: str | Path, what: str) -> Path:
    """A file that will be written later (replacing an older one): refuse a folder there, or a
    place that cannot be written."""
    p = Path(path)
    if p.is_dir():
        raise DataError(f"{what} {str(p)!r} is a folder, expected a file name; choose a file path")
    if p.exists() and not os.access(p, os.W_OK):
        raise DataError(f"{what} {str(p)!r} is not writable; fix its permissions or choose another file")
    _check_parent(p, what)
    return p


def check_input_file(path: str | Path, what: str, expected: str) -> Path:
    """A file that must exist (checked before a library prints its own warning about it)."""
    p = Path(path)
    if not p.exists():
        raise DataError(f"{what} {str(p)!r} not found; expected {expected}")
    if not p.is_file():
        raise DataError(f"{what} {str(p)!r} is a folder, expected {expected}")
    return p
