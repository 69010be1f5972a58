"""Recorded scenes (``rigd capture`` folders) replayed as a source."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path

from capture.multiview import Multiview
from capture.pacing import Pacer
from capture.recorder import find_scenes, read_scene
from capture.source import RigSource
from rig.errors import DataError

log = logging.getLogger("rigd.capture.scenes")


class SceneDirSource(RigSource):
    """The scenes under ``root``, paced at ``fps`` so that PNG decoding does not eat the
    trainer's CPU. Timestamps are replay time (``time.monotonic_ns()``).

    laps: read the folder this many times, then ``capture()`` raises StopIteration (the
        pipeline's "no more scenes"); None cycles forever.
    gate: ``gate(timeout_s) → bool``, asked before each read after the first: True when the next
        scene may be read now, False after waiting up to ``timeout_s`` (asked again until
        :meth:`close`). ``rigd finetune --data`` reads a scene only when the one before it is
        stored and, once the ring buffer is full, when training has moved on
        (:class:`rig.app.datafeed.DataFeed`).
    """

    kind = "recorded"

    def __init__(self, root: str | Path, fps: float = 5.0, *, laps: int | None = None,
                 gate: Callable[[float], bool] | None = None):
        self.paths = find_scenes(root)
        if not self.paths:
            raise DataError(f"--data {str(root)!r}: no recorded scenes found; record some with "
                            "`rigd capture --out DIR`")
        self.root = root
        self.bad: list[tuple[Path, str]] = []  # (scene, why) skipped
        self.pacer = Pacer(fps)
        self.laps = laps
        self.gate = gate
        self._closed = threading.Event()
        self._i = 0

    def open(self) -> None:
        self._closed.clear()
        self.pacer.reset()

    @property
    def done(self) -> bool:
        """True once every lap was read (never with ``laps`` None)."""
        return self.laps is not None and self._i >= self.laps * len(self.paths)

    def capture(self) -> Multiview:
        if self.gate is not None and self._i > 0:
            while not self.gate(0.2):
                if self._closed.is_set():
                    raise StopIteration
        if self.done or self._closed.is_set():
            raise StopIteration
        self.pacer.wait()
        while True:
            if self.done:  # the lap's last scenes were bad
                raise StopIteration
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

    def recent(self, n: int) -> list[Path]:
        """The last ``n`` distinct scenes read, newest first."""
        k = min(n, self._i, len(self.paths))
        return [self.paths[(self._i - 1 - j) % len(self.paths)] for j in range(k)]

    def close(self) -> None:
        self._closed.set()  # a capture() waiting at the gate returns

    def stats(self) -> dict[str, float]:
        return {"replayed": float(self._i), "scenes": float(len(self.paths)),
                "bad_scenes": float(len(self.bad)), "done": float(self.done)}

    @property
    def rectified(self) -> bool:
        return True
