"""Recorded scenes (``rigd capture`` folders) replayed as a source."""

from __future__ import annotations

import time
from pathlib import Path

from capture.multiview import Multiview
from capture.pacing import Pacer
from capture.recorder import find_scenes, read_scene
from capture.source import RigSource
from rig.errors import DataError


class SceneDirSource(RigSource):
    """The scenes under ``root``, cycling forever, paced at ``fps`` so that PNG decoding does not
    eat the trainer's CPU. Timestamps are replay time (``time.monotonic_ns()``)."""

    kind = "recorded"

    def __init__(self, root: str | Path, fps: float = 5.0):
        self.paths = find_scenes(root)
        if not self.paths:
            raise DataError(f"--data {str(root)!r}: no recorded scenes found; record some with "
                            "`rigd capture --out DIR`")
        self.pacer = Pacer(fps)
        self._i = 0

    def open(self) -> None:
        self.pacer.reset()

    def capture(self) -> Multiview:
        self.pacer.wait()
        path = self.paths[self._i % len(self.paths)]
        self._i += 1
        mv = read_scene(path)
        mv.seq = self._i - 1
        mv.timestamps_ns = {v: time.monotonic_ns() for v in mv.images}
        return mv

    def close(self) -> None:
        pass

    def stats(self) -> dict[str, float]:
        return {"replayed": float(self._i), "scenes": float(len(self.paths))}

    @property
    def rectified(self) -> bool:
        return True
