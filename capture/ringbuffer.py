"""A fixed-capacity, preallocated, thread-safe ring buffer of rectified scenes.

The online loop trains on random samples of recent scenes while capture keeps writing new ones.
Everything is allocated once at the rectified working size (``capacity × views × H × W × 3``
bytes of images, plus ground truth when the rig knows it), so the daemon's memory is flat and
stated at start-up (:attr:`RingBuffer.nbytes`).

Policies:

- **drop oldest**: a full buffer overwrites its oldest slot and counts it (``overwritten``);
- **skip near-duplicates**: a static rig looking at a static scene yields the same view set over
  and over; training on fifty copies of one scene is how online adaptation over-fits. A scene
  whose center view differs from the last *accepted* one by less than ``min_change`` (mean
  absolute difference of a 32×32 grey thumbnail, in grey levels 0–255) is skipped and counted;
- **held-back scenes**: every ``holdout_every``-th accepted scene goes to a small separate ring
  that training never samples; the collapse guard scores checkpoints on it;
- **aligned crops**: :meth:`sample` cuts the *same* window out of every view of a scene (the
  views are rectified, so a crop keeps epipolar lines on rows and disparities unchanged).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from capture.multiview import Multiview
from rig.errors import DataError
from rig.views import rig_order

THUMB = 32  # thumbnail side for the near-duplicate test (px)


@dataclass
class Batch:
    """Training samples, numpy, ready for the trainer's tensors.

    images: view → (B, h, w, 3) uint8 RGB, the same crop window in every view of a sample.
    scales: view → (B,) float32 baseline ratio s_k of each sample.
    gt_disparity: (B, h, w) float32 center disparity (0 = unknown) or None if no sample has it.
    occlusion: side view → (B, h, w) bool or None.
    seqs: (B,) int64 capture sequence numbers (for logs and tests).
    origins: (B, 2) int64 top-left corner (y, x) of each crop in the full image.
    grab_ns: (B,) int64 latest ``time.monotonic_ns()`` grab time of each scene's views.
    proxy, proxy_keep: (B, h, w) float32 reference px and bool, the per-scene labels of the
        buffer's ``annotate`` hook (the online loop's multiscopic SGBM proxy), or None.
    """

    images: dict[str, np.ndarray]
    scales: dict[str, np.ndarray]
    gt_disparity: np.ndarray | None
    occlusion: dict[str, np.ndarray] | None
    seqs: np.ndarray
    origins: np.ndarray
    grab_ns: np.ndarray | None = None
    proxy: np.ndarray | None = None
    proxy_keep: np.ndarray | None = None

    @property
    def size(self) -> int:
        return int(self.seqs.shape[0])

    def select(self, idx) -> Batch:
        """The samples ``idx`` (an index array, a slice or a list) as a Batch of their own."""
        def pick(x):
            return None if x is None else x[idx]

        return Batch(
            images={v: a[idx] for v, a in self.images.items()},
            scales={v: a[idx] for v, a in self.scales.items()},
            gt_disparity=pick(self.gt_disparity),
            occlusion=None if self.occlusion is None else {v: a[idx] for v, a in self.occlusion.items()},
            seqs=self.seqs[idx], origins=self.origins[idx], grab_ns=pick(self.grab_ns),
            proxy=pick(self.proxy), proxy_keep=pick(self.proxy_keep))


def thumbnail(image: np.ndarray) -> np.ndarray:
    """(THUMB, THUMB) float32 grey thumbnail of an (H, W, 3) uint8 RGB image, levels 0–255."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    return cv2.resize(grey, (THUMB, THUMB), interpolation=cv2.INTER_AREA).astype(np.float32)


def scene_change(a: np.ndarray, b: np.ndarray) -> float:
    """Mean absolute difference of two thumbnails (grey levels): 0 for identical scenes."""
    return float(np.mean(np.abs(a - b)))


class _Slots:
    """Preallocated storage for ``n`` scenes (one ring: training or held-back)."""

    def __init__(self, n: int, views: list[str], h: int, w: int, with_gt: bool,
                 with_proxy: bool = False):
        self.images = np.zeros((n, len(views), h, w, 3), np.uint8)
        self.proxy = np.zeros((n, h, w), np.float32) if with_proxy else None
        self.keep = np.zeros((n, h, w), bool) if with_proxy else None
        self.scales = np.ones((n, len(views)), np.float32)
        self.gt = np.zeros((n, h, w), np.float32) if with_gt else None
        self.occ = np.zeros((n, len(views), h, w), bool) if with_gt else None
        self.has_gt = np.zeros(n, bool)
        self.seq = np.full(n, -1, np.int64)
        self.grab = np.zeros(n, np.int64)
        self.focal = np.zeros(n, np.float32)
        self.baseline = np.zeros(n, np.float32)
        self.count = 0  # filled slots
        self.head = 0  # next slot to write

    @property
    def nbytes(self) -> int:
        arrays = [self.images, self.scales, self.has_gt, self.seq, self.grab, self.focal, self.baseline]
        arrays += [a for a in (self.gt, self.occ, self.proxy, self.keep) if a is not None]
        return int(sum(a.nbytes for a in arrays))

    def write(self, mv: Multiview, views: list[str],
              labels: tuple[np.ndarray, np.ndarray] | None = None) -> bool:
        """Copy ``mv`` (and its ``labels``: proxy, keep) into the next slot; True when it
        overwrote an older scene."""
        i = self.head
        if self.proxy is not None and labels is not None:
            self.proxy[i], self.keep[i] = labels
        for k, v in enumerate(views):
            self.images[i, k] = mv.images[v]
            self.scales[i, k] = mv.scale(v) if v != "center" else 1.0
        self.has_gt[i] = False
        if self.gt is not None and mv.gt_disparity is not None:
            self.gt[i] = np.nan_to_num(mv.gt_disparity, nan=0.0, posinf=0.0, neginf=0.0)
            for k, v in enumerate(views):
                occ = mv.occlusion.get(v)
                self.occ[i, k] = occ if occ is not None else False
            self.has_gt[i] = True
        self.seq[i] = mv.seq
        self.grab[i] = max(mv.timestamps_ns.values()) if mv.timestamps_ns else 0
        self.focal[i] = mv.focal_px or 0.0
        self.baseline[i] = mv.baseline_ref_m
        self.head = (i + 1) % len(self.seq)
        overwrote = self.count == len(self.seq)
        self.count = min(self.count + 1, len(self.seq))
        return overwrote

    def newest_index(self) -> int:
        return (self.head - 1) % len(self.seq)


class RingBuffer:
    """Fixed-capacity ring of rectified view sets at one size.

    capacity: training scenes held; views: view names (must include ``center``);
    height, width: rectified size (px); with_gt: also store ground truth (sim rig);
    min_change: near-duplicate threshold in grey levels (0 disables the test);
    holdout_every, holdout_capacity: every n-th accepted scene is held back (0 disables).
    annotate: computes per-pixel labels of an accepted scene once, when it is stored —
        ``annotate(mv) → (proxy (H, W) float32, keep (H, W) bool)`` (the online loop passes the
        multiscopic SGBM proxy, online/proxy.py) — so training steps never recompute them.
    """

    def __init__(
        self,
        capacity: int,
        views: list[str] | tuple[str, ...],
        height: int,
        width: int,
        *,
        with_gt: bool = False,
        min_change: float = 0.5,
        holdout_every: int = 0,
        holdout_capacity: int = 4,
        annotate: Callable[[Multiview], tuple[np.ndarray, np.ndarray]] | None = None,
    ):
        views = rig_order(list(views))
        if capacity < 1:
            raise ValueError(f"capacity must be ≥ 1, got {capacity}")
        if "center" not in views or len(views) < 2:
            raise ValueError(f"views must include center and a side view, got {views}")
        self.views = views
        self.height, self.width = int(height), int(width)
        self.capacity = int(capacity)
        self.min_change = float(min_change)
        self.holdout_every = int(holdout_every)
        self.annotate = annotate
        with_proxy = annotate is not None
        self._train = _Slots(capacity, views, self.height, self.width, with_gt, with_proxy)
        self._hold = (
            _Slots(holdout_capacity, views, self.height, self.width, with_gt, with_proxy)
            if holdout_every > 0
            else None
        )
        self._lock = threading.Lock()
        self._not_empty = threading.Condition(self._lock)
        self._last_thumb: np.ndarray | None = None
        self.offered = 0
        self.accepted = 0
        self.skipped_similar = 0
        self.overwritten = 0
        self.held_back = 0
        self.version = 0  # increments with each accepted scene

    # -- sizes ---------------------------------------------------------------------------------
    @property
    def nbytes(self) -> int:
        """Bytes preallocated for scenes (training + held-back)."""
        return self._train.nbytes + (self._hold.nbytes if self._hold is not None else 0)

    def __len__(self) -> int:
        with self._lock:
            return self._train.count

    @property
    def fill(self) -> float:
        """Fraction of training slots in use (0–1)."""
        return len(self) / self.capacity

    def describe(self) -> str:
        return (
            f"ring buffer: {self.capacity} scenes × {len(self.views)} views × "
            f"{self.height}×{self.width} px = {self.nbytes} bytes preallocated"
        )

    # -- writing -------------------------------------------------------------------------------
    def push(self, mv: Multiview) -> bool:
        """Store ``mv`` unless it nearly repeats the last accepted scene; True when stored.

        Raises DataError when the view set or size does not fit the buffer (a rectifier set up
        for another size, or a rig file whose views changed).
        """
        missing = [v for v in self.views if v not in mv.images]
        if missing:
            raise DataError(
                f"scene {mv.seq}: expected views {self.views}, missing {missing}; "
                "the ring buffer was sized for another rig"
            )
        shapes = {v: mv.images[v].shape[:2] for v in self.views}
        if any(s != (self.height, self.width) for s in shapes.values()):
            raise DataError(
                f"scene {mv.seq}: expected {self.height}×{self.width} rectified views, got "
                f"{ {v: f'{s[0]}×{s[1]}' for v, s in shapes.items()} }; check rectify.width/height"
            )
        thumb = thumbnail(mv.images["center"])
        with self._lock:
            similar = (self.min_change > 0 and self._last_thumb is not None
                       and scene_change(thumb, self._last_thumb) < self.min_change)
        # labels outside the lock (SGBM takes tens of ms): readers keep sampling meanwhile
        labels = self.annotate(mv) if self.annotate is not None and not similar else None
        with self._lock:
            self.offered += 1
            if similar:
                self.skipped_similar += 1
                return False
            self._last_thumb = thumb
            self.accepted += 1
            self.version += 1
            if self._hold is not None and self.accepted % self.holdout_every == 0:
                self._hold.write(mv, self.views, labels)
                self.held_back += 1
            else:
                if self._train.write(mv, self.views, labels):
                    self.overwritten += 1
                self._not_empty.notify_all()
            return True

    def wait_for(self, n: int, timeout: float | None = None) -> bool:
        """Block until at least ``n`` training scenes are stored (or ``timeout`` s pass)."""
        with self._not_empty:
            return self._not_empty.wait_for(lambda: self._train.count >= n, timeout=timeout)

    # -- reading -------------------------------------------------------------------------------
    def sample(
        self, batch: int, crop_hw: tuple[int, int], rng: np.random.Generator
    ) -> Batch:
        """``batch`` random training scenes (with replacement), each cut to one random
        ``crop_hw`` = (h, w) window shared by all its views. Raises ValueError when empty."""
        ch, cw = min(crop_hw[0], self.height), min(crop_hw[1], self.width)
        with self._lock:
            n = self._train.count
            if n == 0:
                raise ValueError("ring buffer is empty")
            idx = rng.integers(0, n, size=batch)
            ys = rng.integers(0, self.height - ch + 1, size=batch)
            xs = rng.integers(0, self.width - cw + 1, size=batch)
            return self._gather(self._train, idx, ys, xs, ch, cw)

    def holdout(self) -> Batch | None:
        """All held-back scenes, full size (None when there are none)."""
        with self._lock:
            if self._hold is None or self._hold.count == 0:
                return None
            n = self._hold.count
            zeros = np.zeros(n, np.int64)
            return self._gather(self._hold, np.arange(n), zeros, zeros, self.height, self.width)

    def newest(self) -> Batch | None:
        """The newest accepted scene (training or held-back ring), full size, as a 1-batch."""
        with self._lock:
            rings = [r for r in (self._train, self._hold) if r is not None and r.count]
            if not rings:
                return None
            ring = max(rings, key=lambda r: r.seq[r.newest_index()])
            i = np.array([ring.newest_index()])
            z = np.zeros(1, np.int64)
            return self._gather(ring, i, z, z, self.height, self.width)

    def recent(self, n: int) -> Batch | None:
        """The newest ``n`` training scenes (fewer if the buffer holds fewer), full size."""
        with self._lock:
            ring = self._train
            if ring.count == 0:
                return None
            k = min(n, ring.count)
            idx = (ring.head - 1 - np.arange(k)) % len(ring.seq)
            z = np.zeros(k, np.int64)
            return self._gather(ring, idx, z, z, self.height, self.width)

    def newest_meta(self) -> dict[str, float]:
        """Focal (px) and reference baseline (m) of the newest training scene (0 if unknown)."""
        with self._lock:
            if self._train.count == 0:
                return {"focal_px": 0.0, "baseline_m": 0.0}
            i = self._train.newest_index()
            return {"focal_px": float(self._train.focal[i]), "baseline_m": float(self._train.baseline[i])}

    def _gather(self, ring: _Slots, idx, ys, xs, ch: int, cw: int) -> Batch:
        images = {v: np.empty((len(idx), ch, cw, 3), np.uint8) for v in self.views}
        scales = {v: ring.scales[idx, k].copy() for k, v in enumerate(self.views)}
        with_gt = ring.gt is not None and bool(ring.has_gt[idx].any())
        gt = np.zeros((len(idx), ch, cw), np.float32) if with_gt else None
        occ = (
            {v: np.zeros((len(idx), ch, cw), bool) for v in self.views if v != "center"}
            if with_gt
            else None
        )
        for b, (i, y, x) in enumerate(zip(idx, ys, xs, strict=True)):
            for k, v in enumerate(self.views):
                images[v][b] = ring.images[i, k, y : y + ch, x : x + cw]
                if occ is not None and v in occ:
                    occ[v][b] = ring.occ[i, k, y : y + ch, x : x + cw]
            if gt is not None and ring.has_gt[i]:
                gt[b] = ring.gt[i, y : y + ch, x : x + cw]
        proxy = keep = None
        if ring.proxy is not None:
            proxy = np.stack([ring.proxy[i, y:y + ch, x:x + cw] for i, y, x in zip(idx, ys, xs, strict=True)])
            keep = np.stack([ring.keep[i, y:y + ch, x:x + cw] for i, y, x in zip(idx, ys, xs, strict=True)])
        return Batch(
            images=images,
            scales=scales,
            gt_disparity=gt,
            occlusion=occ,
            seqs=ring.seq[idx].copy(),
            origins=np.stack([np.asarray(ys), np.asarray(xs)], axis=1).astype(np.int64),
            grab_ns=ring.grab[idx].copy(),
            proxy=proxy,
            proxy_keep=keep,
        )

    def stats(self) -> dict[str, float]:
        with self._lock:
            return {
                "buffer_fill": self._train.count / self.capacity,
                "buffer_scenes": float(self._train.count),
                "buffer_offered": float(self.offered),
                "buffer_accepted": float(self.accepted),
                "buffer_skipped_similar": float(self.skipped_similar),
                "buffer_overwritten": float(self.overwritten),
                "buffer_held_back": float(self.held_back),
            }
