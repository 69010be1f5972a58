"""The online fine-tuning loop: a background thread that trains on ring-buffer samples.

One step = sample ``batch`` scenes with one aligned random crop each → ``Trainer.step`` (the
paper's self-supervised multiscopic loss). Around it:

- **checkpoints**: ``<dir>/latest.pt`` every ``checkpoint_every`` steps and at shutdown, written
  atomically by :mod:`online.checkpoint` (temp file, fsync, rename), so a kill -9 leaves the
  previous complete file; ``<dir>/last_good.pt`` is the last state the collapse guard accepted;
- **non-finite steps**: the trainer skips a step whose loss or gradients are not finite and
  reports ``skipped``; the loop counts them (``skipped_steps``);
- **collapse guard**: online adaptation is known to collapse to flat disparity after a few
  hundred steps, and a collapsed net can still look fine on the batches it was trained on. Every
  ``guard_every`` steps the self-supervised loss of the current weights and of the last good
  weights are compared on the *held-back* scenes (never trained on). Clearly worse
  (> ``guard_margin`` relative) → roll back to the last good state (weights and optimizer) and
  say so; otherwise the current state becomes the last good one;
- **resume**: :func:`resume` restores weights, optimizer and step count from ``latest.pt`` (falling
  back to ``last_good.pt`` if it is corrupt), else from ``--checkpoint``, else from the default
  weights ``online/weights/<preset>.pt`` when shipped, else a fresh init — and says which;
- **telemetry**: every step its loss terms and the step rate go to the Rerun stream; every
  ``show_every`` steps the loop publishes a copy of its weights (:meth:`FinetuneLoop.published_weights`)
  for the live view (:mod:`online.liveview`), which runs the newest grabbed set through its own
  copy of the net on its own thread and reports its EPE / Bad-2 back (:meth:`FinetuneLoop.record_live`).

Torch threads are capped (``torch.set_num_threads``) so capture keeps real time on a small CPU.
"""

from __future__ import annotations

import collections
import copy
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from capture.ringbuffer import Batch, RingBuffer
from online.consistency import REVERSED, checked_match, trainer_matcher
from rig.configfile import NON_NEGATIVE, POSITIVE, setting
from rig.errors import DataError
from rig.views import reference_view

log = logging.getLogger("rigd.online.finetune")

# RIGD_WEIGHTS_DIR overrides where the shipped default weights are looked for (the daemon tests
# point it at an empty folder, so their runs start from a fresh init whether or not weights ship)
DEFAULT_WEIGHTS_DIR = Path(os.environ.get("RIGD_WEIGHTS_DIR")
                           or Path(__file__).resolve().parent / "weights")
LATEST = "latest.pt"
LAST_GOOD = "last_good.pt"


@dataclass
class LoopConfig:
    """Loop policy (the rig file's ``finetune.loop:``). Periods in steps. The batch size and
    crop are the trainer's (:class:`online.trainer.TrainConfig`), cut to the buffer's size.

    show_every: publish the weights to the live view (online.liveview) every this many steps.
    guard_every, guard_margin: every this many steps (0: never) score the held-back scenes; roll back to
        the last good weights when the loss rose by more than this fraction.
    min_scenes: scenes the buffer must hold before the first step.
    n_eval_scenes: fixed scenes scored at start and end (the sim rig's summary).
    """

    checkpoint_dir: str = "checkpoints"
    checkpoint_every: int = setting(100, POSITIVE)
    show_every: int = setting(5, POSITIVE)
    guard_every: int = setting(25, NON_NEGATIVE)  # 0 = no guard
    guard_margin: float = setting(0.15, NON_NEGATIVE)
    min_scenes: int = setting(2, POSITIVE)
    # steps this run (not counting resumed ones)
    max_steps: int | None = setting(None, derived="the command line's --steps")
    n_eval_scenes: int = setting(4, NON_NEGATIVE)
    # torch's intra-op threads (process-wide: the live view's inference shares them). null:
    # 1 on a live rig, where capture and the live view must keep real time beside training;
    # torch's default (one per core, as `rigd train`) for `rigd finetune --data`, whose source
    # stops once the folder is read: there the training thread gets the cores
    torch_threads: int | None = setting(None, POSITIVE)
    # `--data` with more scenes than the buffer holds: once it is full, read one more scene
    # (replacing the oldest) every this many steps, round the folder for as long as the run
    # lasts (a folder that fits is read once). Each read costs its labels (two SGBM runs)
    refill_every: int = setting(4, POSITIVE)
    # the training thread's nice increment (Linux, per thread; 0 = as the process): a higher
    # value lets capture and the live view go first on a shared CPU, and training takes what
    # they leave. bench_live_loop, 640×480 sim, live scale 2, 180 s, load ≈ 5 (a training run
    # beside it): nice 0 → grab → Rerun p95 0.49 s, 0.166 steps/s; 5 → 0.47 s, 0.075; 10 →
    # 0.38 s, 0.041 (the sim's own rendering takes what training gives up; a real camera's
    # grab is cheap). 0 keeps the learner's share; raise it where the viewer lags
    nice: int = setting(0, NON_NEGATIVE)
    seed: int = 0
    # at the end, keep the start weights when the run made the held-back photometric loss
    # worse (set for `rigd finetune --data`: a deployment set adapted offline)
    rollback_at_end: bool = False


def lower_priority(increment: int) -> int | None:
    """Raise the calling thread's nice value by ``increment`` (Linux: ``setpriority`` on a
    thread id sets that thread only; threads it starts later inherit it). Returns the new
    value, or None where the platform does not allow it (logged, never fatal)."""
    if increment <= 0:
        return None
    try:
        tid = threading.get_native_id()
        now = os.getpriority(os.PRIO_PROCESS, tid)
        os.setpriority(os.PRIO_PROCESS, tid, min(19, now + increment))
        return os.getpriority(os.PRIO_PROCESS, tid)
    except (AttributeError, OSError) as e:
        log.debug("training thread priority unchanged: %s", e)
        return None


_TORCH_DEFAULT_THREADS: list[int] = []  # torch's own choice, read before anyone changed it


def torch_threads_for(cfg: LoopConfig, recorded: bool) -> int:
    """The intra-op thread count of a run: ``cfg.torch_threads`` where set, else 1 on a live
    rig and torch's default (one per core, what `rigd train` uses) on recorded scenes."""
    import torch

    if not _TORCH_DEFAULT_THREADS:
        _TORCH_DEFAULT_THREADS.append(torch.get_num_threads())
    if cfg.torch_threads:
        return int(cfg.torch_threads)
    return _TORCH_DEFAULT_THREADS[0] if recorded else 1


@dataclass
class LoopStats:
    steps_run: int = 0
    skipped_steps: int = 0
    rollbacks: int = 0
    guard_checks: int = 0
    checkpoints: int = 0
    last_loss: dict[str, float] = field(default_factory=dict)
    live_metrics: dict[str, float] = field(default_factory=dict)
    # (step, EPE, Bad-2) of the newest scene each time it was shown (the last 200)
    live_history: collections.deque = field(default_factory=lambda: collections.deque(maxlen=200))
    step_times: collections.deque = field(default_factory=lambda: collections.deque(maxlen=16))
    first_step_t: float | None = None  # time.monotonic() at the end of the run's first step

    @property
    def steps_per_s(self) -> float:
        """Over the last 16 steps (the status line's figure)."""
        t = list(self.step_times)
        return 0.0 if len(t) < 2 else (len(t) - 1) / max(t[-1] - t[0], 1e-9)

    @property
    def run_steps_per_s(self) -> float:
        """Over the whole run, from the end of its first step (which also warms caches up) to
        the end of its last: the figure to set beside `rigd train`'s (benchmarks/)."""
        if self.first_step_t is None or self.steps_run < 2:
            return 0.0
        return (self.steps_run - 1) / max(self.step_times[-1] - self.first_step_t, 1e-9)


# -- numpy batch → trainer batch -----------------------------------------------------------
def to_tensors(batch: Batch, device=None) -> dict:
    """Ring-buffer Batch → ``{"images": {view: (B,3,h,w) float [0,1]}, "scales": {view: (B,)}}``."""
    import torch

    images = {
        v: torch.from_numpy(np.ascontiguousarray(a)).to(device).permute(0, 3, 1, 2).float().div_(255.0)
        for v, a in batch.images.items()
    }
    scales = {v: torch.from_numpy(s).to(device).float() for v, s in batch.scales.items()}
    out = {"images": images, "scales": scales}
    if batch.proxy is not None:
        out["proxy"] = torch.from_numpy(np.ascontiguousarray(batch.proxy))[:, None].to(device)
        out["proxy_keep"] = torch.from_numpy(np.ascontiguousarray(batch.proxy_keep))[:, None].to(device)
    return out


def center_crop(batch: Batch, crop_hw: tuple[int, int]) -> Batch:
    """The same Batch cut to its central ``crop_hw`` window (held-back scoring at train size)."""
    h, w = next(iter(batch.images.values())).shape[1:3]
    ch, cw = min(crop_hw[0], h), min(crop_hw[1], w)
    y, x = (h - ch) // 2, (w - cw) // 2
    sl = (slice(None), slice(y, y + ch), slice(x, x + cw))
    return Batch(
        images={v: a[sl] for v, a in batch.images.items()},
        scales=batch.scales,
        gt_disparity=None if batch.gt_disparity is None else batch.gt_disparity[sl],
        occlusion=None if batch.occlusion is None else {v: o[sl] for v, o in batch.occlusion.items()},
        seqs=batch.seqs,
        origins=batch.origins + np.array([y, x]),
        grab_ns=batch.grab_ns,
        proxy=None if batch.proxy is None else batch.proxy[sl],
        proxy_keep=None if batch.proxy_keep is None else batch.proxy_keep[sl],
    )


def predict_reference(trainer, batch: Batch, device=None, guide: bool = False,
                      pair_only: bool = False, guide_cfg=None,
                      min_width: int | None = None,
                      lr_check: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Center disparity (B, H, W) px in reference-baseline units and log σ (B, H, W).
    guide: a guided trainer takes each set's multiscopic proxy as its hint (online/guide.py:
    two SGBM runs per set; the evaluations do, the live view where ``finetune.live.guided``).
    pair_only: match the center–reference pair alone (the proxy still uses every view).
    guide_cfg: the hint's ``online.proxy.ProxyConfig`` (default ``online.guide.GUIDE_PROXY``).
    min_width: upsample narrower sets first (online/network.py ``match_many``).
    lr_check: unguided only, > 0: the reference pair with the net's own left–right check at
    this threshold, px, and StereoSGBM's speckle filter (online/consistency.py, what ``rigd
    infer --no-guide`` writes): the pair matched both ways, twice the network time."""
    import torch

    t = to_tensors(batch, device)
    images = t["images"]
    if pair_only:
        images = {v: images[v] for v in ("center", reference_view(images))}
    guides = None
    if guide and getattr(trainer, "guided", False):
        from online.guide import GUIDE_PROXY, batch_guides

        guides = {v: g.to(device) for v, g in batch_guides(
            batch.images, {v: s for v, s in batch.scales.items() if v != "center"},
            guide_cfg or GUIDE_PROXY).items() if v in images}
    ref = reference_view(images)
    with torch.no_grad():
        if lr_check > 0 and guides is None and ref in REVERSED:
            disp, log_sigma, _ = checked_match(trainer_matcher(trainer, min_width=min_width),
                                               images["center"], {ref: images[ref]}, lr_check)
        else:
            disp, log_sigma = trainer.predict(images, guides, min_width=min_width)[ref]
    s = batch.scales[ref].reshape(-1, 1, 1)
    return disp[:, 0].float().cpu().numpy() / s, log_sigma[:, 0].float().cpu().numpy()


def score(pred: np.ndarray, batch: Batch) -> dict[str, float] | None:
    """Per-scene mean EPE / Bad-t / D1 (online.metrics; Bad-t in %) of ``pred`` (B, H, W)
    against the batch's ground truth, or None when the scenes have none."""
    if batch.gt_disparity is None:
        return None
    from online.metrics import disparity_metrics, mean_metrics

    occ = batch.occlusion.get(reference_view(batch.occlusion)) if batch.occlusion else None
    rows = []
    for b in range(pred.shape[0]):
        gt = batch.gt_disparity[b]
        valid = np.isfinite(gt) & (gt > 0)
        if valid.any():
            rows.append(disparity_metrics(pred[b], gt, valid, None if occ is None else occ[b]))
    if not rows:
        return None
    return {k: float(v) for k, v in mean_metrics(rows).items()}


# -- checkpoints -----------------------------------------------------------------------------
def save_state(trainer, path: Path, meta: dict) -> None:
    from online.checkpoint import save_checkpoint

    save_checkpoint(path, trainer, extra=meta)


def load_state(trainer, path: Path) -> dict:
    """Load ``path`` into ``trainer`` (weights, optimizer, step count); returns its metadata.
    Raises DataError for a corrupt file or another preset."""
    from online.checkpoint import load_checkpoint

    return load_checkpoint(path, trainer).get("extra", {})


def resume(trainer, checkpoint_dir: Path, explicit: str | None, preset: str) -> str:
    """Restore ``trainer`` and return one line saying where it started from.

    Order: ``latest.pt`` in the checkpoint folder (a restart resumes), else ``last_good.pt``,
    else ``explicit`` (``--checkpoint``), else the shipped default weights, else fresh init.
    Stray temp files from a killed write are never read (and are removed)."""
    checkpoint_dir.mkdir(parents=True, exist_ok=True)
    for tmp in checkpoint_dir.glob(".*.tmp*"):
        log.info("removing incomplete checkpoint %s (a write was interrupted)", tmp)
        tmp.unlink(missing_ok=True)
    for name in (LATEST, LAST_GOOD):
        p = checkpoint_dir / name
        if not p.is_file():
            continue
        try:
            load_state(trainer, p)
            note = (f" (--checkpoint {explicit} not used: this folder's own run continues; pass "
                    "another --checkpoint-dir to start from it)" if explicit else "")
            return f"resumed from {p} at step {trainer.step_count}{note}"
        except DataError as e:
            log.warning("checkpoint %s is unusable (%s); trying the next one", p, e)
    if explicit:
        load_state(trainer, Path(explicit))  # a bad --checkpoint is the user's error: raise
        return f"started from --checkpoint {explicit} (step {trainer.step_count})"
    default = DEFAULT_WEIGHTS_DIR / f"{preset}.pt"
    if default.is_file():
        load_state(trainer, default)
        return f"started from the default weights {default}"
    return (
        f"no checkpoint in {checkpoint_dir}, no --checkpoint and no default weights {default}: "
        "starting from a fresh initialisation"
    )


class FinetuneLoop:
    """The background training thread. ``start()``; ``stop()`` finishes the current step and
    writes the final checkpoint; ``summary()`` says how the disparity error moved.

    trainer: an ``online.trainer.Trainer`` (already resumed).
    make_reference: builds a second trainer holding the last good weights (collapse guard).
    on_frame: callable receiving ``online.stream.StreamFrame`` objects (``RerunStream.submit``).
    """

    def __init__(
        self,
        cfg: LoopConfig,
        buffer: RingBuffer,
        trainer,
        *,
        make_reference: Callable[[], object] | None = None,
        on_frame: Callable[[object], object] | None = None,
        device=None,
        on_exit: Callable[[], object] | None = None,
    ):
        self.cfg = cfg
        self.on_exit = on_exit  # run last on the training thread (the daemon's CPU ledger)
        self.buffer = buffer
        self.trainer = trainer
        self.on_frame = on_frame
        self.device = device
        self.dir = Path(cfg.checkpoint_dir)
        self.stats = LoopStats()
        self._rng = np.random.default_rng(cfg.seed)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.failed: BaseException | None = None
        self.done = threading.Event()  # max_steps reached (or the thread ended)
        self.heartbeat = time.monotonic()  # last sign of life of the thread (for the watchdog)
        self._lock = threading.Lock()  # held while the trainer is used (step, save, predict)
        self._reference = make_reference() if make_reference is not None else None
        self._good_state = copy.deepcopy(trainer.state_dict())
        self._good_step = trainer.step_count
        if self._reference is not None:
            self._reference.load_state_dict(self._good_state)
        self.eval_set: Batch | None = None
        self.start_metrics: dict[str, float] | None = None
        self.end_metrics: dict[str, float] | None = None
        self.eval_time_s = 0.0  # how long scoring the fixed evaluation set took at the start
        self.start_step = trainer.step_count
        self._start_state = copy.deepcopy(self._good_state)
        self.heldback: list[dict] | None = None  # the held-back scenes, one trainer batch each
        self._heldback_seqs: list[int] = []  # and their capture sequence numbers
        self.eval_interrupted = False  # a stop came before the start evaluation finished
        self.heldback_loss: dict[str, float] = {}
        self.rolled_back_at_end = False
        self.adapted_step: int | None = None  # the step the run reached before an end rollback
        tc = trainer.cfg  # the trainer owns batch and crop; the crop is cut to the buffer's size
        self.batch = tc.batch
        self.crop = (min(tc.crop[0], buffer.height), min(tc.crop[1], buffer.width))
        self._published: tuple[int, dict] | None = None  # (step, weights) for the live view
        self._publish_weights()

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self) -> FinetuneLoop:
        self._thread = threading.Thread(target=self._run, name="finetune", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 8.0) -> bool:
        """Ask the thread to stop after its current step, wait, then write ``latest.pt``.
        Returns True when the thread stopped and the checkpoint was written."""
        self._stop.set()
        stopped = True
        if self._thread is not None:
            self._thread.join(timeout_s)
            stopped = not self._thread.is_alive()
            if not stopped:
                log.warning("finetune: the step did not finish within %.1f s", timeout_s)
                return False
        if self.stats.steps_run > 0 or not (self.dir / LATEST).exists():
            self.checkpoint("shutdown")
        return stopped

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def checkpoint(self, why: str) -> Path:
        path = self.dir / LATEST
        with self._lock:
            save_state(self.trainer, path, self._meta(why))
        self.stats.checkpoints += 1
        log.info("checkpoint %s written at step %d (%s)", path, self.trainer.step_count, why)
        return path

    def _meta(self, why: str) -> dict:
        return {
            "why": why,
            "step": int(self.trainer.step_count),
            "skipped_steps": int(self.stats.skipped_steps),
            "rollbacks": int(self.stats.rollbacks),
            "wall_time": time.time(),
        }

    # -- the thread ----------------------------------------------------------------------------
    def _run(self) -> None:
        import torch

        if self.cfg.torch_threads:  # None: the process's setting (the daemon resolves it)
            torch.set_num_threads(self.cfg.torch_threads)
        lower_priority(self.cfg.nice)
        try:
            while not self._stop.is_set() and not self.buffer.wait_for(self.cfg.min_scenes, 0.2):
                self.heartbeat = time.monotonic()
            if self._stop.is_set():
                return
            self._snapshot_eval_set()
            while not self._stop.is_set():
                if self.cfg.max_steps is not None and self.stats.steps_run >= self.cfg.max_steps:
                    break
                self.heartbeat = time.monotonic()
                self._one_step()
        except BaseException as e:  # record it: the daemon reports it and exits non-zero
            self.failed = e
            log.exception("finetune: the training thread failed")
        finally:
            if self.on_exit is not None:
                self.on_exit()
            self.done.set()

    def _one_step(self) -> None:
        cfg = self.cfg
        batch = self.buffer.sample(self.batch, self.crop, self._rng)
        with self._lock:
            losses = self.trainer.step(to_tensors(batch, self.device))
        st = self.stats
        st.steps_run += 1
        st.step_times.append(time.monotonic())
        if st.first_step_t is None:
            st.first_step_t = st.step_times[-1]
        finite = all(math.isfinite(v) for v in losses.values())
        if losses.get("skipped", 0.0) >= 1.0 or not finite:
            st.skipped_steps += 1
            log.warning(
                "step %d skipped: non-finite loss or gradients (%d skipped so far)",
                self.trainer.step_count, st.skipped_steps,
            )
        st.last_loss = {k: float(v) for k, v in losses.items()}
        step = self.trainer.step_count
        self._emit_scalars(step, losses)
        if st.steps_run % cfg.show_every == 0 or st.steps_run == 1:
            self._publish_weights()
        if cfg.guard_every and st.steps_run % cfg.guard_every == 0:
            self._guard()
        if st.steps_run % cfg.checkpoint_every == 0:
            self.checkpoint(f"every {cfg.checkpoint_every} steps")

    # -- collapse guard --------------------------------------------------------------------------
    def _guard(self) -> None:
        hold = self.buffer.holdout()
        if hold is None or self._reference is None:
            return
        t = to_tensors(center_crop(hold, self.crop), self.device)
        with self._lock:
            cur = float(self.trainer.evaluate_loss(t))
        ref = float(self._reference.evaluate_loss(t))
        self.stats.guard_checks += 1
        worse = not math.isfinite(cur) or (math.isfinite(ref) and cur > ref * (1 + self.cfg.guard_margin) + 1e-9)
        if worse:
            self.stats.rollbacks += 1
            with self._lock:
                self.trainer.load_state_dict(copy.deepcopy(self._good_state))
            log.warning(
                "collapse guard: held-back loss %.4f vs %.4f for the last good state (step %d), "
                "more than %.0f%% worse: rolled back to step %d (rollback %d)",
                cur, ref, self._good_step, 100 * self.cfg.guard_margin, self._good_step,
                self.stats.rollbacks,
            )
            return
        with self._lock:
            self._good_state = copy.deepcopy(self.trainer.state_dict())
            self._good_step = self.trainer.step_count
            save_state(self.trainer, self.dir / LAST_GOOD, self._meta("collapse guard passed"))
        self._reference.load_state_dict(self._good_state)
        log.debug("collapse guard: held-back loss %.4f (last good %.4f): step %d is good",
                  cur, ref, self._good_step)

    # -- evaluation and telemetry ----------------------------------------------------------------
    def _snapshot_eval_set(self) -> None:
        """Fix the scenes the start/end summary is scored on (sim rig: they have ground truth):
        the newest ``n_eval_scenes`` (waiting up to 10 s for the buffer to hold that many)."""
        deadline = time.monotonic() + 10.0
        while (not self.buffer.wait_for(self.cfg.n_eval_scenes, 0.2)
               and time.monotonic() < deadline and not self._stop.is_set()):
            pass
        scenes = self.buffer.recent(self.cfg.n_eval_scenes)
        hold = self.buffer.holdout() or scenes
        t_start = time.monotonic()
        if hold is not None:
            from online.adapt import photometric_of

            # one scene at a time, for the same reason as the evaluation below
            per_scene = self._per_scene(hold)
            losses: list[float] = []
            for b in per_scene:
                if self._stop.is_set():
                    break
                with self._lock:
                    losses.append(photometric_of(self.trainer, [b]))
            if len(losses) == len(per_scene):
                self.heldback, self._heldback_seqs = per_scene, hold.seqs.tolist()
                self.heldback_loss["before"] = float(np.mean(losses))
                log.info("held-back photometric loss at start: %.4f on %d scene(s)",
                         self.heldback_loss["before"], hold.size)
        if scenes is None or scenes.gt_disparity is None:
            return
        # scene by scene, so that a stop request waits for one scene's inference, never the
        # whole set's (14 s at 640×480 on a loaded 2-core machine, longer than the 10 s stop
        # bound: the process used to exit with this thread inside torch and abort)
        self.start_metrics = self.evaluate(scenes, interruptible=True)
        if self.start_metrics is None:
            # None also when no scene has a valid ground-truth pixel: only a stop interrupts
            self.eval_interrupted = self._stop.is_set()
            return
        self.eval_set = scenes
        # the held-back loss and the scoring both: the end of the run repeats the two
        self.eval_time_s = time.monotonic() - t_start
        log.info("start: EPE %.3f px, Bad-2 %.2f %% on %d fixed scene(s)",
                 self.start_metrics["epe"], self.start_metrics["bad2"], self.eval_set.size)

    def evaluate(self, batch: Batch, interruptible: bool = False) -> dict[str, float] | None:
        """EPE / Bad-t of the current weights on ``batch`` (None without ground truth), one
        scene at a time; ``interruptible``: None as soon as a stop is requested."""
        preds = []
        for i in range(batch.size):
            if interruptible and self._stop.is_set():
                return None
            with self._lock:
                pred, _ = predict_reference(self.trainer, batch.select([i]), self.device,
                                            guide=True)
            preds.append(pred)
        return score(np.concatenate(preds), batch) if preds else None

    def finish_summary(self) -> dict[str, object]:
        """Score the held-back scenes (rolling back to the start weights when the run made
        them worse and ``rollback_at_end`` is set) and the fixed evaluation set again; return
        the start/end summary."""
        if self.heldback is not None and "before" in self.heldback_loss and self.stats.steps_run:
            from online.adapt import photometric_of

            self._heldback_of_the_end()
            with self._lock:
                after = photometric_of(self.trainer, self.heldback)
            self.heldback_loss["after"] = after
            if self.cfg.rollback_at_end and after > self.heldback_loss["before"]:
                self.adapted_step = int(self.trainer.step_count)
                with self._lock:
                    self.trainer.load_state_dict(copy.deepcopy(self._start_state))
                self.rolled_back_at_end = True
                log.warning("held-back photometric loss rose %.4f → %.4f: rolled back to the "
                            "start weights (step %d)", self.heldback_loss["before"], after,
                            self.start_step)
                self.checkpoint("rolled back: the run made the held-back loss worse")
        if self.eval_set is not None and self.start_metrics is not None:
            self.end_metrics = self.evaluate(self.eval_set)
        return self.summary()

    def _per_scene(self, batch: Batch) -> list[dict]:
        """``batch`` as one trainer batch per scene (held-back scoring, scene by scene)."""
        return [to_tensors(batch.select([i]), self.device) for i in range(batch.size)]

    def _heldback_of_the_end(self) -> None:
        """Score the start weights again on every held-back scene the buffer holds now, when
        it holds others than at the start: the start's score is of the scenes stored when
        the first step was due (the Middlebury triplets' `--data` run: one, where its folder
        holds back two, the other's labels still being computed), and before/after must be
        of the same scenes. Needs the reference trainer (the daemon's loops have one)."""
        from online.adapt import photometric_of

        hold = self.buffer.holdout()
        if hold is None or self._reference is None:
            return
        if sorted(hold.seqs.tolist()) == sorted(self._heldback_seqs):
            return
        per_scene = self._per_scene(hold)
        # the guard's reference is done with (the loop has stopped): it scores the start now
        self._reference.load_state_dict(copy.deepcopy(self._start_state))
        before = float(np.mean([photometric_of(self._reference, [b]) for b in per_scene]))
        log.info("held-back photometric loss of the start weights on the %d held-back scene(s) "
                 "of the end: %.4f (at the start, on %d: %.4f)", len(per_scene), before,
                 len(self.heldback), self.heldback_loss["before"])
        self.heldback, self.heldback_loss["before"] = per_scene, before
        self._heldback_seqs = hold.seqs.tolist()

    def summary(self) -> dict[str, object]:
        st = self.stats
        return {
            "start_step": self.start_step,
            "end_step": int(self.trainer.step_count),
            "steps_run": st.steps_run,
            "skipped_steps": st.skipped_steps,
            "rollbacks": st.rollbacks,
            "guard_checks": st.guard_checks,
            "checkpoints": st.checkpoints,
            "start": self.start_metrics,
            "end": self.end_metrics,
            "eval_scenes": 0 if self.eval_set is None else self.eval_set.size,
            "last_loss": st.last_loss,
            "live": [list(r) for r in list(st.live_history)],  # the live view appends meanwhile
            "heldback_loss": dict(self.heldback_loss),
            "heldback_scenes": len(self.heldback) if self.heldback is not None else 0,
            "eval_interrupted": self.eval_interrupted,
            "rolled_back_at_end": self.rolled_back_at_end,
            # the end-of-run guard's verdict: the start weights kept (latest.pt holds them),
            # the step the discarded adaptation had reached
            "kept_start_weights": self.rolled_back_at_end,
            "adapted_step": self.adapted_step,
            "steps_per_s": st.run_steps_per_s,
        }

    def _emit_scalars(self, step: int, losses: dict[str, float]) -> None:
        if self.on_frame is None:
            return
        from online.stream import StreamFrame

        scalars = {f"loss/{k}": v for k, v in losses.items() if k != "skipped" and math.isfinite(v)}
        scalars["train/steps_per_s"] = self.stats.steps_per_s
        scalars["drops/skipped_steps"] = float(self.stats.skipped_steps)
        scalars["drops/rollbacks"] = float(self.stats.rollbacks)
        self.on_frame(StreamFrame(step=step, scalars=scalars))

    # -- the live view's side (online.liveview) -------------------------------------------------
    def _publish_weights(self) -> None:
        """Copy the weights (under the lock, on the training thread) for the live view."""
        with self._lock:
            state = {k: v.detach().clone() for k, v in self.trainer.net.state_dict().items()}
            self._published = (int(self.trainer.step_count), state)

    def published_weights(self) -> tuple[int, dict] | None:
        """(step, model state dict) last published by the training thread; never waits for a
        step (a reference swap, no lock)."""
        return self._published

    def record_live(self, step: int, metrics: dict[str, float]) -> None:
        """The live view's metrics of the newest set it showed (the summary's live history)."""
        self.stats.live_metrics = metrics
        self.stats.live_history.append((step, metrics["epe"], metrics["bad2"]))
