"""When ``rigd finetune --data`` reads its next recorded scene.

A deployment folder is read to be learnt from, not watched: replaying it in a loop labelled
(two SGBM runs), rectified and showed the same scenes again and again, and every lap took the
CPU from the training thread (0.03 steps/s against 0.125 for ``rigd train`` on the same four
scenes, issue 23). So the folder's source (:class:`capture.scene_source.SceneDirSource`) asks
this gate before each read:

- one scene at a time: the next is read only when the one before it has left the pipeline
  (stored in the ring buffer with its labels, or refused), so none is dropped unread and
  reading never runs beside labelling;
- a folder that fits the buffer is read once (the source's ``laps=1``) and the source stops;
- a larger folder fills the buffer, then reads one more scene (which replaces the oldest)
  every ``refill_every`` training steps, going round the folder for as long as the run lasts:
  every scene gets its turn, and labelling costs one scene per ``refill_every`` steps.

:class:`StoredScenes` feeds the live view (when a viewer sink is set) with the stored scenes
in turn, in place of the pipeline's newest grab, which no longer changes once the source stops.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from capture.multiview import Multiview
from capture.pipeline import resize_multiview
from capture.recorder import read_scene


class DataFeed:
    """The gate of a recorded source (``gate(timeout_s) → bool``, see the module docstring).

    in_flight: sets read but not yet through the pipeline (``Pipeline.in_flight``), bound
        with :meth:`attach` once the pipeline exists.
    full: True when the ring buffer holds as many training scenes as it has slots.
    steps: training steps done so far (``FinetuneLoop.stats.steps_run``).
    refill_every: training steps between two reads once the buffer is full.
    """

    def __init__(self, full: Callable[[], bool], steps: Callable[[], int], refill_every: int):
        if refill_every < 1:
            raise ValueError(f"expected refill_every ≥ 1, got {refill_every}")
        self.full = full
        self.steps = steps
        self.refill_every = refill_every
        self.in_flight: Callable[[], int] = lambda: 0
        self.refills = 0  # scenes read into a full buffer
        self._last_refill_step: int | None = None

    def attach(self, in_flight: Callable[[], int]) -> None:
        self.in_flight = in_flight

    def __call__(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while True:
            if self._may_read():
                return True
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            time.sleep(min(left, 0.02))  # a labelled scene or a step is 0.1–10 s away

    def _may_read(self) -> bool:
        if self.in_flight() > 0:
            return False
        if not self.full():
            return True
        step = self.steps()
        if self._last_refill_step is None:
            self._last_refill_step = step  # the buffer just filled: training goes first
        if step - self._last_refill_step < self.refill_every:
            return False
        self._last_refill_step = step
        self.refills += 1
        return True


class StoredScenes:
    """The live view's sets in ``--data`` mode: the scenes the ring buffer holds, in turn (the
    last ``capacity`` the source read), each read again from its folder at the working size.
    Callable as :meth:`capture.pipeline.Pipeline.newest` is (``after_seq``, ``fresh`` are
    ignored: every call is the next scene). Reading a scene back costs its PNG decodes, on
    the live view's thread and inside its bounded share — not its labels, not the buffer.
    """

    def __init__(self, source, capacity: int, size: tuple[int, int]):
        self.source = source
        self.capacity = capacity
        self.size = size
        self.shown = 0

    def __call__(self, after_seq: int | None = None, timeout_s: float = 0.0,
                 fresh: bool = False) -> Multiview | None:
        paths = self.source.recent(self.capacity)
        if not paths:
            time.sleep(timeout_s)
            return None
        path = paths[self.shown % len(paths)]
        self.shown += 1
        mv = resize_multiview(read_scene(path), *self.size)
        mv.seq = self.shown
        mv.timestamps_ns = {v: time.monotonic_ns() for v in mv.images}
        return mv
