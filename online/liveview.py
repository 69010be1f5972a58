"""The live view: the newest grabbed set → disparity → the Rerun stream, on its own thread.

Training steps take seconds on a small CPU; a viewer that waited for them showed what the rig saw
several seconds ago. :class:`LiveView` runs beside the training thread instead:

- at most ``rate_hz`` times a second (the stream's own rate, :class:`online.stream.StreamConfig`)
  it takes the next set grabbed (``newest``: :meth:`capture.pipeline.Pipeline.newest` with
  ``fresh``, which decodes and rectifies that one set only) — never a backlog, never a set it
  already showed, never one that waited for it;
- it runs inference on **its own copy** of the network. The training thread publishes a copy of
  its weights every ``show_every`` steps (:meth:`online.finetune.FinetuneLoop.published_weights`,
  copied under the loop's lock by the training thread itself), and the live view loads the newest
  published copy between two frames: inference never holds, or waits for, the training lock;
- it matches the center view with the **reference** side view only (the one pair whose disparity
  it shows and scores; the other pairs cost inference time and showed nowhere), at 1/``scale`` of
  the working size (:class:`LiveViewConfig`);
- it submits a :class:`online.stream.StreamFrame` carrying the set's grab time (``grab_ns``),
  so the stream's grab → log latency is exact, and the disparity and σ at the size they were
  inferred at (values in px of the working size: the stream draws them as they are, and
  upsampling them first only cost time and bytes). The frame's ``step`` is the training step of
  the weights that made it;
- only then, off the grab → display path, it scores the prediction (upsampled to the working
  size) against the set's ground truth where there is one (the sim rig), reports the metrics
  back (``on_metrics``: the loop's live history, used by the summary) and submits them as a
  scalar frame (``eval/epe``, ``eval/bad2``) at the same step and capture time.

Torch's intra-op thread count is process-wide in this build (``torch.set_num_threads`` in one
thread changes it for all), so the live view does not set it: ``finetune.loop.torch_threads``
(1 by default) holds for both threads.
"""

from __future__ import annotations

import collections
import logging
import statistics
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import cv2
import numpy as np

from capture.multiview import Multiview
from capture.ringbuffer import Batch
from online.finetune import predict_reference, score
from rig.configfile import NON_NEGATIVE, setting
from rig.errors import DataError
from rig.views import reference_view

log = logging.getLogger("rigd.online.liveview")


@dataclass
class LiveViewConfig:
    """The rig file's ``finetune.live:``. ``scale``: infer at 1/scale of the working size (1, 2
    or 4; the viewer shows the disparity at that size beside the full-size colour views, and
    the metrics score it upsampled to the working size) — a faster, coarser live view on a busy
    CPU; training is unaffected."""

    # 2 by default: inference cost goes with the pixel count, so half size is about 4× cheaper —
    # what keeps grab → display under a second on a CPU that also trains (at 640×480, full
    # size took 1.4 s alone); a rig file sets 1 for full detail or 4 on a very busy CPU
    scale: int = setting(2, (lambda v: v in (1, 2, 4), "1, 2 or 4"))
    # Guide the live view's net with each set's multiscopic proxy (online/guide.py), computed
    # from all its views at the inference size and passed to the center–right pair, as
    # `rigd infer` does. Off by default: the hint costs two SGBM runs per frame on the CPU
    # the trainer shares (see docs/RESULTS.md §1 for what it adds to grab → display).
    guided: bool = False
    # Upsample the shown pair (after ``scale``) by a power of two until it is as wide as this
    # before the net, and bring the maps back (online/network.py ``match_many``): for a camera
    # much smaller than the weights' training scale (640 px wide), which they fail on — a
    # 160×120 sim pair scores 7.9 px as given, 0.19 px upsampled to 640 (docs/RESULTS.md §3a).
    # Costs the larger forward: null (off) by default.
    min_width: int | None = setting(None, (lambda v: v >= 16, "≥ 16 px (or null: off)"))
    # Unguided frames: the net's own left–right check at this threshold, px (online/
    # consistency.py; what `rigd infer --no-guide` writes at its default 2): the shown pair
    # matched both ways, the pixels that disagree and SGBM's speckles background-filled
    # (figures measured before the speckle filter, which §0i adds). On the 640×480 sim
    # (seeds 3–6, shipped weights) at scale 2: Bad-2 4.88 → 4.06 %, in the occlusions 48.8 →
    # 26.3 % (EPE 0.505 → 0.521 px: the fill is coarse); at scale 1: 2.35 → 1.72 %. It doubles
    # the frame's network time, on the CPU the trainer shares, so it is off (0) by default; a
    # rig with CPU to spare sets 2
    lr_check: float = setting(0.0, NON_NEGATIVE)
    # `rigd finetune --data` with a viewer sink: the live view shows the stored scenes in turn
    # and rests after each frame so that it is busy at most this fraction of the time (a frame
    # of t seconds is followed by t·(1/share − 1) s of rest); the training thread gets the
    # rest of the CPU. Without a viewer sink (`--rerun none`) it is off
    data_share: float = setting(0.1, (lambda v: 0 < v <= 1, "a fraction in (0, 1]"))


def rest_after(spent_s: float, share: float | None) -> float:
    """Seconds to rest after a frame that took ``spent_s`` so that frames take at most
    ``share`` of the time (0 for None: no bound)."""
    if share is None or share >= 1:
        return 0.0
    return max(0.0, spent_s) * (1.0 / share - 1.0)


def batch_of(mv: Multiview) -> Batch:
    """A rectified view set as a 1-scene :class:`~capture.ringbuffer.Batch` (full size)."""
    views = mv.views
    gt = occ = None
    if mv.gt_disparity is not None:
        gt = np.nan_to_num(np.asarray(mv.gt_disparity, np.float32), nan=0.0, posinf=0.0,
                           neginf=0.0)[None]
        h, w = mv.size
        occ = {v: (mv.occlusion[v] if v in mv.occlusion else np.zeros((h, w), bool))[None]
               for v in views if v != "center"}
    return Batch(
        images={v: mv.images[v][None] for v in views},
        scales={v: np.array([mv.scale(v) if v != "center" else 1.0], np.float32) for v in views},
        gt_disparity=gt, occlusion=occ, seqs=np.array([mv.seq], np.int64),
        origins=np.zeros((1, 2), np.int64), grab_ns=np.array([grab_ns(mv)], np.int64),
    )


def grab_ns(mv: Multiview) -> int:
    """The set's grab time: its latest view's ``time.monotonic_ns()`` (as the ring buffer's)."""
    return int(max(mv.timestamps_ns.values())) if mv.timestamps_ns else 0


def reference_pair(batch: Batch) -> Batch:
    """The batch with only the center and the reference side view (what the live view shows)."""
    keep = ("center", reference_view(batch.images))
    return Batch(images={v: batch.images[v] for v in keep},
                 scales={v: batch.scales[v] for v in keep}, gt_disparity=batch.gt_disparity,
                 occlusion=batch.occlusion, seqs=batch.seqs, origins=batch.origins,
                 grab_ns=batch.grab_ns)


def downscale(batch: Batch, scale: int) -> Batch:
    """The batch's images at 1/scale (area filter), for a cheaper inference."""
    if scale == 1:
        return batch
    h, w = next(iter(batch.images.values())).shape[1:3]
    size = (max(1, w // scale), max(1, h // scale))
    images = {v: np.stack([cv2.resize(a[b], size, interpolation=cv2.INTER_AREA)
                           for b in range(a.shape[0])]) for v, a in batch.images.items()}
    return Batch(images=images, scales=batch.scales, gt_disparity=None, occlusion=None,
                 seqs=batch.seqs, origins=batch.origins, grab_ns=batch.grab_ns)


class LiveView:
    """The live-view thread. ``start()``, ``stop()``; ``shown`` counts frames submitted.

    newest: ``newest(after_seq, timeout_s, fresh) → Multiview | None`` (``Pipeline.newest``).
    model: the live view's own trainer (an ``online.trainer.Trainer``; only ``predict`` and
        ``net`` are used), never the one that trains.
    weights: ``() → (step, model state dict) | None``: the newest weights the trainer published
        (``FinetuneLoop.published_weights``); loaded when their step changed.
    rate_hz: frames per second at most (0: as fast as sets and inference allow).
    on_frame: receives each :class:`online.stream.StreamFrame` (``RerunStream.submit``).
    on_metrics: ``(step, metrics)`` for each shown set with ground truth.
    max_share: rest after each frame so that frames take at most this fraction of the time
        (:func:`rest_after`; None: ``rate_hz`` alone paces).
    """

    def __init__(self, cfg: LiveViewConfig, newest: Callable[..., Multiview | None], model, *,
                 weights: Callable[[], tuple[int, dict] | None] | None = None,
                 rate_hz: float = 2.0, on_frame: Callable[[object], object] | None = None,
                 on_metrics: Callable[[int, dict], None] | None = None, device=None,
                 max_share: float | None = None):
        self.cfg = cfg
        self.newest = newest
        self.model = model
        self.weights = weights
        self.rate_hz = rate_hz
        self.on_frame = on_frame
        self.on_metrics = on_metrics
        self.device = device
        self.max_share = max_share
        self.busy_s = 0.0  # wall time spent on frames (fetch, inference, scoring)
        self.step = 0  # training step of the weights in use
        self.shown = 0
        self.refreshes = 0
        self.rejected = 0  # sets that did not fit (DataError), skipped
        self.last_seq: int | None = None
        self.last_grab_ns: int | None = None
        self.infer_times: collections.deque = collections.deque(maxlen=32)  # s per inference
        self.failed: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.refresh()

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self) -> LiveView:
        self._thread = threading.Thread(target=self._run, name="liveview", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 3.0) -> bool:
        """Stop after the current frame; True when the thread ended within ``timeout_s``."""
        self._stop.set()
        if self._thread is None:
            return True
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.warning("live view: the frame in progress did not finish within %.1f s", timeout_s)
            return False
        return True

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -- work ----------------------------------------------------------------------------------
    def refresh(self) -> bool:
        """Load the trainer's newest published weights when they are newer; True if loaded."""
        got = self.weights() if self.weights is not None else None
        if got is None or (self.refreshes and got[0] == self.step):
            return False
        step, state = got
        self.model.net.load_state_dict(state)
        self.step = int(step)
        self.refreshes += 1
        return True

    def _run(self) -> None:
        period = 1.0 / self.rate_hz if self.rate_hz > 0 else 0.0
        next_t = time.monotonic()
        try:
            while not self._stop.is_set():
                wait = next_t - time.monotonic()
                if wait > 0 and self._stop.wait(wait):
                    break
                t0 = time.monotonic()
                try:
                    mv = self.newest(after_seq=self.last_seq, timeout_s=0.5, fresh=True)
                except DataError as e:
                    self.rejected += 1
                    log.warning("live view: set skipped: %s", e)
                    continue
                if mv is None:
                    continue
                self.refresh()
                self.show(mv)
                # the next frame one period after this one was handed over, so it never waits
                # in the stream for the stream's own rate limit (the same rate_hz)
                spent = time.monotonic() - t0
                self.busy_s += spent
                next_t = time.monotonic() + max(period, rest_after(spent, self.max_share))
        except BaseException as e:  # recorded: the daemon stops on it
            self.failed = e
            log.exception("live view: the thread failed")

    def show(self, mv: Multiview) -> None:
        """Infer on ``mv``, submit its frame, then score it and submit the metrics."""
        import torch

        from online.stream import StreamFrame

        self.last_seq = mv.seq
        batch = batch_of(mv)
        s = self.cfg.scale
        t0 = time.monotonic()
        with torch.inference_mode():
            if self.cfg.guided:  # the hint from every view, the net on the shown pair only
                from online.guide import GUIDE_PROXY

                # the hint's SGBM search at 1/scale: the range shrinks with the images (the
                # SGBM runs are most of what a guided frame costs more)
                hint_cfg = replace(GUIDE_PROXY, max_disp=max(16, GUIDE_PROXY.max_disp // s))
                pred, log_sigma = predict_reference(self.model, downscale(batch, s),
                                                    self.device, guide=True, pair_only=True,
                                                    guide_cfg=hint_cfg,
                                                    min_width=self.cfg.min_width)
            else:
                pred, log_sigma = predict_reference(
                    self.model, downscale(reference_pair(batch), s), self.device,
                    min_width=self.cfg.min_width, lr_check=self.cfg.lr_check)
        self.infer_times.append(time.monotonic() - t0)
        disp, sig = pred[0] * s, log_sigma[0]  # disparity in px of the working size
        self.last_grab_ns = grab_ns(mv)
        self.shown += 1
        capture_time = mv.wall_time or time.time()
        if self.on_frame is not None:
            self.on_frame(StreamFrame(
                step=self.step, capture_time_s=capture_time, images=dict(mv.images),
                disparity=disp, log_sigma=sig, focal_px=float(mv.focal_px or 0.0),
                baseline_m=float(mv.baseline_ref_m), grab_ns=self.last_grab_ns or None,
                paced=True,
            ))
        if batch.gt_disparity is None:
            return
        h, w = mv.size
        full = disp if disp.shape == (h, w) else cv2.resize(disp, (w, h),
                                                            interpolation=cv2.INTER_LINEAR)
        metrics = score(full[None], batch)
        if not metrics:
            return
        if self.on_metrics is not None:
            self.on_metrics(self.step, metrics)
        if self.on_frame is not None:
            self.on_frame(StreamFrame(step=self.step, capture_time_s=capture_time,
                                      scalars={"eval/epe": metrics["epe"],
                                               "eval/bad2": metrics["bad2"]}))

    def stats(self) -> dict[str, float]:
        t = list(self.infer_times)
        return {"live_shown": float(self.shown), "live_refreshes": float(self.refreshes),
                "live_rejected": float(self.rejected),
                "live_infer_s": statistics.median(t) if t else 0.0}
