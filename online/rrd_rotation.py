"""Rotation of a ``--rerun save`` recording, so that a run without end fits a disk budget.

With ``rerun.rotate_mb`` and/or ``rerun.rotate_minutes`` set, ``rerun.path`` ``DIR/NAME.rrd``
names a series ``DIR/NAME-0001.rrd``, ``NAME-0002.rrd`` …: the stream moves to the next file when
the current one has reached the size or the age, and with ``rerun.keep: N`` only the newest N
files stay (the oldest are deleted as a new one starts). Numbering goes on after the files a
previous run left, so a restart never overwrites one. Each file is a complete recording (the
blueprint and the static data are written again at its start). Budget: about
``keep × rotate_mb`` MB on disk (a file may overshoot its size by one flush of the chunk
batcher, ``rerun.flush_bytes``).
"""

from __future__ import annotations

import logging
import os
import re
import time
from pathlib import Path

log = logging.getLogger("rigd.online.rrd_rotation")


class RotatingFile:
    """The series of files of one rotated recording (no Rerun calls: the stream does those)."""

    def __init__(self, path: str | Path, rotate_mb: float | None, rotate_minutes: float | None,
                 keep: int | None):
        p = Path(path)
        self.folder = p.parent
        self.stem = p.stem
        self.suffix = p.suffix or ".rrd"
        self.rotate_bytes = None if rotate_mb is None else int(rotate_mb * 1e6)
        self.rotate_s = None if rotate_minutes is None else float(rotate_minutes) * 60.0
        self.keep = keep
        self._pattern = re.compile(re.escape(self.stem) + r"-(\d{4,})" + re.escape(self.suffix))
        self.current: Path | None = None
        self.started = 0.0
        self.rotations = 0

    def files(self) -> list[Path]:
        """This series' files on disk, oldest first."""
        found = []
        for f in self.folder.glob(f"{self.stem}-*{self.suffix}"):
            m = self._pattern.fullmatch(f.name)
            if m:
                found.append((int(m.group(1)), f))
        return [f for _, f in sorted(found)]

    def next(self) -> Path:
        """The next file to record to (and delete the oldest beyond ``keep``)."""
        last = self.files()
        index = int(self._pattern.fullmatch(last[-1].name).group(1)) + 1 if last else 1
        self.current = self.folder / f"{self.stem}-{index:04d}{self.suffix}"
        self.started = time.monotonic()
        self._prune(keep_room_for_new=True)
        return self.current

    def due(self) -> bool:
        """True when the current file has reached its size or age."""
        if self.current is None:
            return False
        if self.rotate_s is not None and time.monotonic() - self.started >= self.rotate_s:
            return True
        if self.rotate_bytes is not None:
            try:
                return os.path.getsize(self.current) >= self.rotate_bytes
            except OSError:
                return False
        return False

    def _prune(self, keep_room_for_new: bool) -> None:
        if self.keep is None:
            return
        old = [f for f in self.files() if f != self.current]
        excess = len(old) - (self.keep - 1 if keep_room_for_new else self.keep)
        for f in old[:max(0, excess)]:
            try:
                f.unlink()
                log.info("rerun: removed the oldest recording %s (rerun.keep: %d)", f, self.keep)
            except OSError as e:
                log.warning("rerun: could not remove old recording %s (%s)", f, e.strerror)
