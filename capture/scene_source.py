"""Recorded scenes (``rigd capture`` folders) replayed as a source."""

from __future__ import annotations

import logging
import time
from pathlib import Path

from capture.multiview import Multiview
from capture.pacing import Pacer
from capture.recorder import find_scenes, read_scene
from capture.source import RigSource
from rig.errors import DataError

log = logging.getLogger("rigd.capture.scenes")


class SceneDirSource(RigSource):
    """The scenes under ``root``, cycling forever, paced at ``fps`` so that PNG decoding does not
    eat the trainer's CPU. Timestamps are replay time (``time.monotonic_ns()``)."""

    kind = "recorded"

    def __init__(self, root: str | Path, fps: float = 5.0):
        self.paths = find_scenes(root)
        if not self.paths:
            raise DataError(f"--data {str(root)!r}: no recorded scenes found; record some with "
                            "`rigd capture --out DIR`")
        self.root = root
        self.bad: list[tuple[Path, str]] = []  # (scene, why) skipped
        self.pacer = Pacer(fps)
        self._i = 0

    def open(self) -> None:
        self.pacer.reset()

    def capture(self) -> Multiview:
        self.pacer.wait()
        while True:
            path = self.paths[self._i % len(self.paths)]
            self._i += 1
            try:
                mv = read_scene(path)
                break
            except DataError as e:  # skipped once, counted, never read again on the next lap
                self.bad.append((path, str(e)))
                self.paths.remove(path)
                self._i -= 1
                if not self.paths and len(self.bad) == 1:
                    raise  # the only scene: its own message says it all
                log.warning("skipping bad scene %d of %d: %s", len(self.bad),
                            len(self.paths) + len(self.bad), e)
                if not self.paths:
                    raise DataError(f"--data {str(self.root)!r}: every one of the {len(self.bad)} "
                                    "scene(s) is bad (see the warnings); nothing to train on") from None
        mv.seq = self._i - 1
        mv.timestamps_ns = {v: time.monotonic_ns() for v in mv.images}
        return mv

    def close(self) -> None:
        pass

    def stats(self) -> dict[str, float]:
        return {"replayed": float(self._i), "scenes": float(len(self.paths)),
                "bad_scenes": float(len(self.bad))}

    @property
    def rectified(self) -> bool:
        return True
