"""The capture pipeline: source → rectify (+ resize to the working size) → ring buffer (→ recorder).

Each stage is one thread; stages hand over through :class:`Mailbox`, a small bounded queue whose
``put`` never blocks: when the consumer is behind, the *oldest* item is dropped and counted. So a
slow rectifier, a busy trainer or a slow disk never stalls the source's own camera reader
threads, and the buffer always receives the freshest scenes.

Faults: a device fault from ``source.capture()`` (:data:`rig.errors.DEVICE_FAULTS`: a camera
unplugged, a rail error) is counted and logged, the source is re-opened after a back-off (0.25 s
doubling to 2 s), and the pipeline carries on; a source that stalls simply yields nothing for a
while, and the fine-tuning loop keeps training on what the buffer holds. A scene that does not
fit (``DataError``) is counted and skipped. Anything else — a programming error, a
``ConfigError`` such as a rail move beyond its limits — is logged with its traceback and stops
the pipeline; ``failed`` holds it and the daemon exits non-zero (systemd restarts it).

Two-phase capture: the capture stage asks the source for a *grabbed* set
(:meth:`capture.source.RigSource.grab_set`: the multi-eye rig pairs and skew-checks on the grab
timestamps and keeps the JPEG bytes), so a set dropped between capture and rectify was never
decoded; the rectify stage decodes the set it takes (:meth:`~capture.source.RigSource.decode_set`,
views in parallel, at the rectifier's :attr:`~calibration.rectify.Rectifier.decode_scale`) and
rectifies it in one remap per view.

Consumers pull at their own rate: the buffer side takes every set, or at most ``take_hz`` sets/s
(the newest each time; the rest are never decoded); anyone else — the live view — calls
:meth:`Pipeline.newest` when it wants a set. A set taken by several consumers is decoded and
rectified once.

Per-stage counters: ``in``, ``out``, ``dropped``, ``errors`` and the output rate (items/s over
the last 32 items), from :meth:`Pipeline.stats`; ``decoded_sets`` counts sets decoded.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field

import cv2
import numpy as np

from capture.camera import RecordingEnded
from capture.multiview import Multiview
from capture.ringbuffer import RingBuffer
from capture.source import RigSource
from rig.errors import DEVICE_FAULTS, DataError
from rig.mailbox import Mailbox

log = logging.getLogger("rigd.capture.pipeline")

BACKOFF_S = (0.25, 2.0)  # first and longest wait before reopening a faulted source


@dataclass
class StageStats:
    """Counters of one stage (thread-safe enough: one writer, readers tolerate a stale value)."""

    name: str
    n_in: int = 0
    n_out: int = 0
    errors: int = 0
    rejected: int = 0  # view sets the source refused as bad data (not a device fault)
    last_error: str = ""
    _times: collections.deque = field(default_factory=lambda: collections.deque(maxlen=32))

    def mark_out(self) -> None:
        self.n_out += 1
        self._times.append(time.monotonic())

    @property
    def rate(self) -> float:
        """Items out per second over the last 32 (0 until two have passed, or when idle > 2 s)."""
        t = list(self._times)
        if len(t) < 2 or time.monotonic() - t[-1] > 2.0 + (t[-1] - t[0]) / (len(t) - 1):
            return 0.0
        return (len(t) - 1) / max(t[-1] - t[0], 1e-9)


def resize_multiview(mv: Multiview, height: int, width: int) -> Multiview:
    """Resize a rectified view set to (height, width): images (area filter), disparity scaled
    by the width ratio, focal length by the same ratio. Used when the rectifier's output size
    differs from the buffer's working size. Returns ``mv`` itself when sizes already match."""
    h, w = mv.size
    if (h, w) == (height, width):
        return mv
    sx = width / w
    interp = cv2.INTER_AREA if sx < 1 else cv2.INTER_LINEAR
    images = {v: cv2.resize(im, (width, height), interpolation=interp) for v, im in mv.images.items()}
    gt = None
    if mv.gt_disparity is not None:
        gt = cv2.resize(mv.gt_disparity, (width, height), interpolation=cv2.INTER_NEAREST) * sx
    occ = {
        v: cv2.resize(o.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST) > 0
        for v, o in mv.occlusion.items()
    }
    return Multiview(
        images=images, timestamps_ns=mv.timestamps_ns, positions_m=mv.positions_m,
        rig_kind=mv.rig_kind, rectified=True,
        focal_px=mv.focal_px * sx if mv.focal_px else mv.focal_px,
        calibration_id=mv.calibration_id, camera_ids=mv.camera_ids,
        camera_settings=mv.camera_settings, gt_disparity=gt, occlusion=occ, seq=mv.seq,
        wall_time=mv.wall_time, extra=mv.extra,
    )


class OncePerSet:
    """``fn(item)`` computed at most once per item however many threads ask for it (the last
    ``keep`` items are remembered); a second caller waits for the first one's result."""

    def __init__(self, fn: Callable[[object], Multiview], keep: int = 2):
        self._fn = fn
        self._keep = keep
        self._lock = threading.Lock()
        self._done: collections.OrderedDict[int, tuple[object, Future]] = collections.OrderedDict()
        self.computed = 0

    def __call__(self, item) -> Multiview:
        with self._lock:
            hit = self._done.get(id(item))
            owner = hit is None or hit[0] is not item
            if owner:
                fut: Future = Future()
                self._done[id(item)] = (item, fut)  # holding item keeps its id unique
                while len(self._done) > self._keep:
                    self._done.popitem(last=False)
            else:
                fut = hit[1]
        if owner:
            try:
                fut.set_result(self._fn(item))
                self.computed += 1
            except BaseException as e:
                fut.set_exception(e)
        return fut.result()


class Pipeline:
    """source → rectify → buffer (→ record), one thread per stage.

    rectifier: callable raw Multiview → rectified Multiview, or None when the source is ideal.
    buffer: the ring buffer that receives every rectified scene (or None, e.g. record-only).
    record: optional callable run on its own thread for every rectified scene (the recorder).
    on_scene: optional cheap callback run on the buffer thread after each push (latest scene).
    size: (height, width) working size; rectified scenes of another size are resized.
    max_scenes: stop capturing after this many view sets (``finished`` is set).
    require_rectified: refuse raw scenes (training needs rectified views; recording raw
        frames does not).
    take_hz: the buffer side takes at most this many sets per second, always the newest (None:
        every set it keeps up with); sets it skips are never decoded.
    """

    def __init__(
        self,
        source: RigSource,
        *,
        rectifier: Callable[[Multiview], Multiview] | None = None,
        buffer: RingBuffer | None = None,
        record: Callable[[Multiview], object] | None = None,
        on_scene: Callable[[Multiview, bool], None] | None = None,
        size: tuple[int, int] | None = None,
        record_queue: int = 8,
        max_scenes: int | None = None,
        require_rectified: bool = True,
        take_hz: float | None = None,
    ):
        self.source = source
        self.rectifier = rectifier
        self.buffer = buffer
        self.record = record
        self.on_scene = on_scene
        self.size = size or ((buffer.height, buffer.width) if buffer is not None else None)
        self.max_scenes = max_scenes
        self.require_rectified = require_rectified
        self.take_hz = take_hz
        self._raw = Mailbox(1 if take_hz else 2)  # paced: the one waiting set is the newest
        self._process = OncePerSet(self._decode_rectify)
        self._latest = None  # the newest grabbed set (for newest())
        self._latest_cv = threading.Condition()
        self._rect = Mailbox(2)
        self._rec_box = Mailbox(record_queue)
        self.stages = {n: StageStats(n) for n in ("capture", "rectify", "buffer", "record")}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.last_skew_ns = 0
        self.last_grab_ns: int | None = None
        self.reopens = 0
        self.finished = threading.Event()  # set when max_scenes were captured (or source ended)
        self.ended: str | None = None  # why a recording used as a camera source ended
        self.failed: BaseException | None = None  # a stage's programming or config error

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self, open_source: bool = True) -> Pipeline:
        """Start the stage threads (opening the source unless the caller already did)."""
        if open_source:
            self.source.open()
        targets = [
            ("capture", self._capture_loop),
            ("rectify", lambda: self._stage("rectify", self._raw, 0, self._rectify,
                                            pace_s=1.0 / self.take_hz if self.take_hz else 0.0)),
            ("buffer", lambda: self._stage("buffer", self._rect, 1, self._buffer)),
        ]
        if self.record is not None:  # a full disk costs scenes, not the run
            targets.append(("record", lambda: self._stage("record", self._rec_box, 2,
                                                          self._record_one, (DataError, OSError))))
        for name, fn in targets:
            t = threading.Thread(target=self._guard(name, fn), name=f"pipeline-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self, timeout_s: float = 3.0) -> list[str]:
        """Stop capture first, then let the downstream stages drain what they hold (within
        ``timeout_s``). Returns the names of threads that did not stop in time."""
        self._stop.set()
        deadline = time.monotonic() + timeout_s
        try:
            self.source.close()  # also unblocks a capture() waiting on a device
        except Exception as e:
            log.warning("pipeline: closing the source failed: %s", e)
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
        stuck = [t.name for t in self._threads if t.is_alive()]
        for name in stuck:
            log.warning("pipeline: thread %s did not stop within %.1f s", name, timeout_s)
        self._threads = [t for t in self._threads if t.is_alive()]
        return stuck

    def in_flight(self) -> int:
        """Sets grabbed that have not yet left the pipeline: stored in (or refused by) the
        buffer, failed on the way, or dropped at a hand-off. A finite recorded source reads
        its next scene only at 0, so that no scene of it is dropped unread."""
        st = self.stages
        left = (st["buffer"].n_out + st["buffer"].errors + st["rectify"].errors
                + self._raw.dropped + self._rect.dropped)
        return st["capture"].n_out - left

    def threads_alive(self) -> int:
        return sum(t.is_alive() for t in self._threads)

    def _guard(self, name: str, fn: Callable[[], None]) -> Callable[[], None]:
        """Run a stage; anything but a device fault or a rejected scene — a programming error, a
        ConfigError — is logged with its traceback and stops the whole pipeline (``failed``)."""
        def run() -> None:
            try:
                fn()
            except Exception as e:
                log.exception("pipeline: stage %s failed; stopping the pipeline", name)
                self.stages[name].errors += 1
                if self.failed is None:
                    self.failed = e
                self._stop.set()
        return run

    # -- stages --------------------------------------------------------------------------------
    def _capture_loop(self) -> None:
        st = self.stages["capture"]
        backoff = BACKOFF_S[0]
        while not self._stop.is_set():
            try:
                mv = self.source.grab_set()
            except StopIteration:
                log.info("pipeline: source has no more scenes")
                self.finished.set()
                return
            except RecordingEnded as e:  # before DEVICE_FAULTS: the end is no fault to reopen
                self.ended = str(e)
                log.info("pipeline: the recording ended (%s)", e)
                self.finished.set()
                return
            except DataError as e:
                # The devices are fine but this view set is not (e.g. the moving-eye rig saw
                # the scene move, after its own retries): count it and go on, no reopen (which
                # would re-handshake the rail for nothing).
                st.rejected += 1
                st.last_error = f"{type(e).__name__}: {e}"
                log.warning("pipeline: view set rejected (%s)", e)
                continue
            except DEVICE_FAULTS as e:
                if self._stop.is_set():
                    return
                st.errors += 1
                st.last_error = f"{type(e).__name__}: {e}"
                log.warning("pipeline: capture failed (%s); reopening in %.2f s", st.last_error, backoff)
                if self._stop.wait(backoff):
                    return
                backoff = min(BACKOFF_S[1], backoff * 2)
                self._reopen()
                continue
            except Exception:
                if self._stop.is_set():  # a source closed under a blocking capture() at shutdown
                    return
                raise
            backoff = BACKOFF_S[0]
            st.n_in += 1
            self.last_skew_ns = mv.skew_ns
            with self._latest_cv:
                self._latest = mv
                self._latest_cv.notify_all()
            self._raw.put(mv)
            st.mark_out()
            if self.max_scenes is not None and st.n_out >= self.max_scenes:
                self.finished.set()
                return

    def _reopen(self) -> None:
        try:
            self.source.close()
            self.source.open()
            self.reopens += 1
            log.info("pipeline: source reopened (%d)", self.reopens)
        except DEVICE_FAULTS as e:
            self.stages["capture"].errors += 1
            log.warning("pipeline: reopening the source failed: %s", e)

    def _stage(self, name: str, inbox: Mailbox, upstream: int, work: Callable[[Multiview], bool],
               faults: tuple[type[BaseException], ...] = (DataError,), pace_s: float = 0.0) -> None:
        """The loop of a downstream stage: take from ``inbox`` until stopping and the upstream
        thread (index ``upstream``) has ended with nothing left; ``work`` returns False to not
        count the item out. ``faults`` (a scene that does not fit) are counted and skipped.
        ``pace_s``: take at most one item per this many seconds."""
        st = self.stages[name]
        up = self._threads[upstream]
        next_take = 0.0
        while True:
            if pace_s and not self._stop.is_set():
                wait = next_take - time.monotonic()
                if wait > 0 and self._stop.wait(wait):
                    continue
            mv = inbox.get(0.1)
            if mv is not None and pace_s:
                next_take = max(next_take + pace_s, time.monotonic())
            if mv is None:
                if self._stop.is_set() and not up.is_alive() and not len(inbox):
                    return
                continue
            st.n_in += 1
            try:
                done = work(mv)
            except faults as e:
                st.errors += 1
                st.last_error = f"{type(e).__name__}: {e}"
                log.warning("pipeline: %s of scene %d failed: %s", name, mv.seq, st.last_error)
                continue
            if done is not False:
                st.mark_out()

    @property
    def decode_scale(self) -> int:
        """The scale the rectifier wants raw frames decoded at (1 without a rectifier)."""
        return int(getattr(self.rectifier, "decode_scale", 1))

    def _decode_rectify(self, grabbed) -> Multiview:
        mv = self.source.decode_set(grabbed, self.decode_scale)
        if not mv.rectified and self.rectifier is not None:
            mv = self.rectifier(mv)
        if not mv.rectified and self.require_rectified:
            raise DataError("scene is not rectified and no rectifier is set")
        if self.size is not None and mv.rectified:
            mv = resize_multiview(mv, *self.size)
        return mv

    def _rectify(self, grabbed) -> None:
        self._rect.put(self._process(grabbed))

    def newest(self, after_seq: int | None = None, timeout_s: float = 0.0,
               fresh: bool = False) -> Multiview | None:
        """The newest grabbed set, decoded and rectified at the working size — on this thread
        unless another consumer took the same set — or None when no set newer than
        ``after_seq`` arrives within ``timeout_s``. For consumers with their own rate (the live
        view); the sets they skip are never decoded for them. DataError when it does not fit.
        ``fresh``: wait for a set grabbed after this call (the live view: the least grab →
        display latency, at the cost of waiting up to one frame period)."""
        deadline = time.monotonic() + timeout_s
        with self._latest_cv:
            if fresh and self._latest is not None:
                after_seq = max(self._latest.seq, -1 if after_seq is None else after_seq)
            while (self._latest is None
                   or (after_seq is not None and self._latest.seq <= after_seq)):
                left = deadline - time.monotonic()
                if left <= 0 or self._stop.is_set():
                    return None
                self._latest_cv.wait(left)
            grabbed = self._latest
        return self._process(grabbed)

    def _buffer(self, mv: Multiview) -> None:
        accepted = self.buffer.push(mv) if self.buffer is not None else True
        self.last_grab_ns = max(mv.timestamps_ns.values()) if mv.timestamps_ns else None
        if self.record is not None:
            self._rec_box.put(mv)
        if self.on_scene is not None:
            self.on_scene(mv, accepted)

    def _record_one(self, mv: Multiview) -> None:
        self.record(mv)

    # -- reporting -----------------------------------------------------------------------------
    def stats(self) -> dict[str, float]:
        """Flat counters: ``<stage>_in/out/errors/rate``, drops per hand-off, skew, source's own."""
        out: dict[str, float] = {}
        for name, st in self.stages.items():
            if name == "record" and self.record is None:
                continue
            out[f"{name}_in"] = float(st.n_in)
            out[f"{name}_out"] = float(st.n_out)
            out[f"{name}_errors"] = float(st.errors)
            out[f"{name}_rejected"] = float(st.rejected)
            out[f"{name}_rate"] = st.rate
        out["dropped_before_rectify"] = float(self._raw.dropped)
        out["decoded_sets"] = float(self._process.computed)
        out["dropped_before_buffer"] = float(self._rect.dropped)
        if self.record is not None:
            out["dropped_before_record"] = float(self._rec_box.dropped)
        out["skew_ms"] = self.last_skew_ns / 1e6
        out["source_reopens"] = float(self.reopens)
        try:
            out.update({f"source_{k}": float(v) for k, v in self.source.stats().items()})
        except Exception as e:  # a driver's stats must not break reporting
            log.debug("pipeline: source stats failed: %s", e)
        return out
