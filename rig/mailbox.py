"""A drop-oldest mailbox: the bounded hand-off between two threads whose ``put`` never blocks.

When the consumer is behind, the *oldest* item is dropped and counted, so a slow stage (a
rectifier, a disk, a viewer) costs items, never stalls its producer (a camera, the trainer).
Used by the capture pipeline and the Rerun stream.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable


class Mailbox:
    """Bounded FIFO hand-off between threads; ``put`` never blocks (drops the oldest)."""

    def __init__(self, capacity: int = 2):
        if capacity < 1:
            raise ValueError(f"expected a capacity ≥ 1, got {capacity}")
        self._items: collections.deque = collections.deque()
        self.capacity = capacity
        self._cv = threading.Condition()
        self.dropped = 0

    def put(self, item) -> bool:
        """Add ``item``; False when the oldest queued item was dropped to make room."""
        with self._cv:
            dropped = len(self._items) >= self.capacity
            if dropped:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self._cv.notify_all()
            return not dropped

    def get(self, timeout: float) -> object | None:
        """The oldest item, or None after ``timeout`` s without one (or after :meth:`wake`)."""
        with self._cv:
            if not self._items:
                self._cv.wait(timeout)
            item = self._items.popleft() if self._items else None
            self._cv.notify_all()  # a drain() may be waiting for the box to empty
            return item

    def drain(self, timeout_s: float, consumer_alive: Callable[[], bool]) -> bool:
        """Wait until the consumer has taken every item (True), it died, or ``timeout_s`` passed."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while self._items and consumer_alive() and time.monotonic() < deadline:
                self._cv.wait(0.05)
            return not self._items

    def wake(self) -> None:
        """Wake a consumer blocked in :meth:`get` (it returns None at once if the box is empty)."""
        with self._cv:
            self._cv.notify_all()

    def __len__(self) -> int:
        return len(self._items)
