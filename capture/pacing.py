"""Pacing: at most ``fps`` items per second, without drift and without bursts after a stall."""

from __future__ import annotations

import time

from capture.multiview import Multiview
from capture.source import RigSource


class Pacer:
    """``wait()`` sleeps until the next slot of a ``fps`` schedule. A late caller is not given
    a burst of catch-up slots: the schedule restarts from now."""

    def __init__(self, fps: float):
        if fps <= 0:
            raise ValueError(f"expected fps > 0, got {fps}")
        self.period_s = 1.0 / fps
        self._next = time.monotonic()

    def reset(self) -> None:
        self._next = time.monotonic()

    def wait(self) -> None:
        delay = self._next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        self._next = max(self._next + self.period_s, time.monotonic())


class PacedSource(RigSource):
    """Wraps a source that returns at once (the sim) so it yields at most ``fps`` view sets
    per second, like a real rig; otherwise rendering would spin a whole core."""

    def __init__(self, inner: RigSource, fps: float):
        self.inner = inner
        self.kind = inner.kind
        self.pacer = Pacer(fps)

    def open(self) -> None:
        self.inner.open()
        self.pacer.reset()

    def capture(self) -> Multiview:
        self.pacer.wait()
        return self.inner.capture()

    def close(self) -> None:
        self.inner.close()

    def stats(self) -> dict[str, float]:
        return self.inner.stats()

    @property
    def rectified(self) -> bool:
        return self.inner.rectified
