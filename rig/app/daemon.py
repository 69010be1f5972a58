"""The online daemon: capture pipeline → ring buffer → fine-tuning thread → Rerun stream, and
beside them the live view (:mod:`online.liveview`: the newest grabbed set → its own copy of the
net → Rerun stream, never waiting for a training step).

:class:`Daemon` wires the stages and runs the main thread's supervision loop: status to the
log, ``STATUS=`` and ``WATCHDOG=1`` to systemd, scalars (capture fps, sync skew, drops, buffer
fill) to the viewer, and the stop conditions (``--steps``, ``--duration``, a signal, a failed
training thread).

Shutdown (first SIGTERM/SIGINT, or the bound reached) in this order: ``STOPPING=1``; stop
capture; stop the live view; let the training thread finish its step; write the checkpoint;
score the fixed evaluation scenes again when time allows (the start/end summary); flush and
close the recording; exit 0 — all within ``stop_timeout_s`` (10 s, systemd's default TimeoutStopSec is
90 s). A guard timer ends the process with status 1 if a stage hangs past the bound. A second
signal exits at once (:class:`rig.app.signals.GracefulStop`).
"""

from __future__ import annotations

import collections
import logging
import os
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from calibration.rectify import rectifier_for
from capture.factory import make_source
from capture.multiview import Multiview
from capture.pipeline import Pipeline, resize_multiview
from capture.ringbuffer import RingBuffer
from capture.scene_source import SceneDirSource
from capture.source import RigSource
from online.checkpoint import set_aside_unusable
from online.finetune import LAST_GOOD, LATEST, FinetuneLoop, resume, torch_threads_for
from online.liveview import LiveView
from online.stream import RerunStream, StreamConfig, StreamFrame
from rig.app.config import RigConfig
from rig.app.datafeed import DataFeed, StoredScenes
from rig.app.sdnotify import Notifier
from rig.cputime import CpuLedger, shares
from rig.errors import DEVICE_FAULTS, DataError

log = logging.getLogger("rigd.app.daemon")

FIRST_SCENE_TIMEOUT_S = 30.0  # device faults of the first capture are retried this long
# the daemon's threads (by name prefix) → where the status line says the CPU went; the worker
# pools (torch's intra-op threads, OpenCV's) go with training in --data mode, where training
# is what uses them once the folder is read, and stand on their own on a live rig
CPU_GROUPS = {"finetune": "training", "pipeline-capture": "capture",
              "pipeline-rectify": "capture", "pipeline-record": "capture",
              "pipeline-buffer": "labels", "liveview": "live view"}


@dataclass
class DaemonOptions:
    """What this run does (the command line's choices; the rig file holds the rest).

    checkpoint: starting weights when the checkpoint folder has no ``latest.pt`` yet.
    checkpoint_dir: overrides ``finetune.checkpoint_dir`` of the rig file.
    steps / duration_s: stop after this many training steps / seconds (None = until signalled).
    data_dir: fine-tune on recorded scenes instead of the live rig.
    """

    checkpoint: str | None = None
    checkpoint_dir: str | None = None
    steps: int | None = None
    duration_s: float | None = None
    data_dir: str | None = None
    record_dir: str | None = None  # also write every rectified scene here (capture.recorder)
    stream: StreamConfig = field(default_factory=StreamConfig)
    status_every_s: float = 1.0
    log_every_s: float = 10.0
    stop_timeout_s: float = 10.0
    device: str | None = None
    holdout_every: int = 8
    min_change: float = 0.5


class Daemon:
    """One run of online fine-tuning. ``run(stop_event)`` blocks until done; returns the exit
    status. Pass ``source`` to replace the rig's (tests: a faulty camera)."""

    def __init__(self, cfg: RigConfig, opts: DaemonOptions, *, source: RigSource | None = None,
                 notifier: Notifier | None = None):
        self.cfg = cfg
        self.opts = opts
        self.notifier = notifier if notifier is not None else Notifier.from_env()
        self.source = source
        self.pipeline: Pipeline | None = None
        self.buffer: RingBuffer | None = None
        self.loop: FinetuneLoop | None = None
        self.live: LiveView | None = None
        self.stream: RerunStream | None = None
        self.started_from = ""
        self.result: dict[str, object] = {}
        self.stop_reason = ""
        self._opened: RigSource | None = None
        self.writer = None
        self.recording_stopped = ""  # why --record stopped writing (a full disk), if it did
        self.feed: DataFeed | None = None  # --data: when the next recorded scene is read
        self.torch_threads = 0
        # set once every part is built and started (what READY=1 tells systemd): an observer
        # may read the loop, the pipeline and the writer from then on
        self.running = threading.Event()
        self.cpu = CpuLedger(CPU_GROUPS, pool_group="training" if opts.data_dir else "pools")
        # (time, ledger) of the last status ticks: the shares cover about one log period
        self._cpu_hist: collections.deque = collections.deque(
            maxlen=max(2, int(opts.log_every_s / max(opts.status_every_s, 1e-3)) + 1))

    # -- construction --------------------------------------------------------------------------
    def _build_source(self) -> RigSource:
        if self.source is not None:
            return self.source
        if self.opts.data_dir:
            # one scene at a time, each once (a larger folder: round it, paced by training)
            loop = self.cfg.finetune.loop
            self.feed = DataFeed(
                full=lambda: self.buffer is not None and len(self.buffer) >= self.buffer.capacity,
                steps=lambda: self.loop.stats.steps_run if self.loop is not None else 0,
                refill_every=loop.refill_every)
            src = SceneDirSource(self.opts.data_dir, gate=self.feed)
            src.laps = 1 if len(src.paths) <= self.cfg.buffer_capacity else None
            return src
        return make_source(self.cfg)

    def _first_scene(self, source: RigSource, rectifier) -> Multiview:
        """One scene, synchronously, to size the buffer (views, resolution, ground truth)."""
        deadline = time.monotonic() + FIRST_SCENE_TIMEOUT_S
        while True:
            try:
                mv = source.capture()
                break
            except DEVICE_FAULTS as e:  # anything else is not going to pass by retrying
                if time.monotonic() > deadline or not getattr(e, "retryable", True):
                    raise  # (a locked rail, an ended recording: reopening does not help)
                log.warning("first capture failed (%s); retrying", e)
                time.sleep(0.5)
                source.close()
                source.open()
        if not mv.rectified and rectifier is not None:
            mv = rectifier(mv)
        return mv

    def _working_size(self, mv: Multiview) -> tuple[int, int]:
        if self.opts.data_dir:
            return mv.size  # recorded scenes keep their size
        return self.cfg.rectify.height, self.cfg.rectify.width

    def _setup(self) -> None:
        import torch

        from online.trainer import Trainer

        fc = self.cfg.finetune
        self.torch_threads = torch_threads_for(fc.loop, recorded=bool(self.opts.data_dir))
        torch.set_num_threads(self.torch_threads)
        source = self._build_source()
        source.open()
        self._opened = source
        rectifier = None if self.opts.data_dir else rectifier_for(self.cfg, source)
        first = self._first_scene(source, rectifier)
        if not first.rectified:
            where = f"--data {self.opts.data_dir}" if self.opts.data_dir else f"rig {self.cfg.name!r}"
            raise DataError(
                f"{where}: expected rectified scenes, got raw frames; fine-tuning needs rectified "
                "views: record with a calibrated rig (`calibration:` in the rig file)"
            )
        h, w = self._working_size(first)
        first = resize_multiview(first, h, w)
        n_recorded = len(source.paths) if self.opts.data_dir else None
        self.buffer = RingBuffer(
            self.cfg.buffer_capacity, first.views, h, w,
            with_gt=first.gt_disparity is not None, min_change=self.opts.min_change,
            # a recorded set smaller than the hold-back period trains on all of its scenes
            holdout_every=(self.opts.holdout_every
                           if n_recorded is None or n_recorded >= 2 * self.opts.holdout_every
                           else 0),
            annotate=_proxy_annotator(fc.train),
        )
        log.info(self.buffer.describe())
        log.info("torch threads: %d%s", self.torch_threads,
                 "" if fc.loop.torch_threads else
                 (" (recorded scenes: the training thread gets the cores)" if self.opts.data_dir
                  else " (live rig: capture and the live view keep theirs)"))
        self.buffer.push(first)

        tcfg = fc.train
        trainer = Trainer(tcfg, device=self.opts.device)
        ckdir = Path(self.opts.checkpoint_dir or fc.loop.checkpoint_dir)
        for note in set_aside_unusable(ckdir, (LATEST, LAST_GOOD), tcfg.preset):
            log.warning(note)
        self.started_from = resume(trainer, ckdir, self.opts.checkpoint, tcfg.preset)
        log.info(self.started_from)

        scfg = self.opts.stream
        scfg.views = tuple(first.views)
        scfg.max_disp = float(trainer.net.preset.max_disp)
        self.stream = RerunStream(scfg).start()
        lcfg = replace(fc.loop, checkpoint_dir=str(ckdir), max_steps=self.opts.steps,
                       torch_threads=self.torch_threads)
        if n_recorded is not None:
            # a folder of N scenes never holds more than N distinct ones (a one-scene folder
            # waited forever for a second); adapting a deployment set offline keeps the start
            # weights when it made the held-back loss worse
            fits = min(n_recorded, self.buffer.capacity)  # (a larger folder goes round)
            lcfg = replace(lcfg, min_scenes=min(lcfg.min_scenes, fits),
                           n_eval_scenes=min(lcfg.n_eval_scenes, fits),
                           rollback_at_end=True)
        device = trainer.device

        def reference():
            return Trainer(tcfg, device=device)

        # the ledger samples the training thread as it ends: Linux forgets an ended thread's
        # CPU time, and a short run's last steps would go uncounted
        self.loop = FinetuneLoop(lcfg, self.buffer, trainer, make_reference=reference,
                                 on_frame=self.stream.submit, device=device,
                                 on_exit=self.cpu.sample)
        record = None
        if self.opts.record_dir:
            from capture.recorder import SceneWriter

            # as `rigd capture`: a scene identical to one in the folder (a replayed --data
            # folder, a frozen camera, a second run into the same folder) is counted, not written
            self.writer = SceneWriter(self.opts.record_dir, dedupe=True)
            record = self._record
            log.info("recording rectified scenes to %s", self.opts.record_dir)
        self.pipeline = Pipeline(source, rectifier=rectifier, buffer=self.buffer, size=(h, w),
                                 record=record,
                                 take_hz=None if self.opts.data_dir else self.cfg.buffer_take_hz)
        if self.feed is not None:
            self.feed.attach(self.pipeline.in_flight)
        if self.opts.data_dir and scfg.sink == "none":
            return  # nobody watches: no live view, its net and its CPU go to training
        # the viewer's inference on its own copy of the net, never queued behind a training
        # step: the newest grabbed set on a live rig; the stored scenes in turn, at a bounded
        # share of the time, on recorded ones
        newest = (StoredScenes(source, self.buffer.capacity, (h, w)) if self.opts.data_dir
                  else self.pipeline.newest)
        self.live = LiveView(fc.live, newest, reference(),
                             weights=self.loop.published_weights, rate_hz=scfg.rate_hz,
                             on_frame=self.stream.submit, on_metrics=self.loop.record_live,
                             device=device,
                             max_share=fc.live.data_share if self.opts.data_dir else None)

    # -- running -------------------------------------------------------------------------------
    def run(self, stop: threading.Event) -> int:
        self.notifier.status("starting")
        try:
            self._setup()
        except BaseException:
            self._abort_setup()
            raise
        self.pipeline.start(open_source=False)
        self.loop.start()
        if self.live is not None:
            self.live.start()
        self.notifier.ready(self._status_line())
        self.running.set()
        t0 = time.monotonic()  # --duration counts from here: fine-tuning time, not start-up
        log.info("ready: fine-tuning on %s", self._source_name())
        wd = self.notifier.watchdog_interval_s
        next_status = next_log = next_wd = time.monotonic()
        while True:
            # wake for the next status/watchdog time, and at least every 0.1 s to notice the end
            due = min(next_status, next_wd) if wd else next_status
            if stop.wait(min(0.1, max(0.0, due - time.monotonic()))):
                self.stop_reason = "signal"
                break
            now = time.monotonic()
            if self.loop.failed is not None:
                self.stop_reason = "training failed"
                break
            if self.pipeline.failed is not None:
                self.stop_reason = "capture failed"
                break
            if self.pipeline.ended is not None:  # a recording used as a camera, not looping
                self.stop_reason = "the recording ended"
                break
            if self.stream.failed is not None:
                self.stop_reason = "streaming failed"
                break
            if self.live is not None and self.live.failed is not None:
                self.stop_reason = "live view failed"
                break
            if self.loop.done.is_set():
                self.stop_reason = f"{self.opts.steps} steps done"
                break
            if self.opts.duration_s is not None and now - t0 >= self.opts.duration_s:
                self.stop_reason = f"{self.opts.duration_s:g} s elapsed"
                break
            if wd and now >= next_wd:
                # Ping only while the trainer thread lives and moves (a step, or a wait for
                # scenes, within 90 % of the watchdog timeout): a hung daemon must be restarted.
                if self.loop.alive and time.monotonic() - self.loop.heartbeat < 1.8 * wd:
                    self.notifier.watchdog()
                next_wd = now + wd
            if now >= next_status:
                self._report_status()
                next_status = now + self.opts.status_every_s
                if now >= next_log:
                    log.info(self._status_line())
                    next_log = now + self.opts.log_every_s
        return self.shutdown()

    def _abort_setup(self) -> None:
        """Release what a failed start-up opened (the rig, a served viewer)."""
        if self.stream is not None:
            self.stream.close(timeout_s=1.0)
        src = self.pipeline.source if self.pipeline is not None else self._opened
        if src is not None:
            try:
                src.close()
            except Exception as e:
                log.debug("closing the source after a failed start: %s", e)
        self.notifier.close()

    def shutdown(self) -> int:
        """Stop everything in order; returns the exit status. After a signal the whole stop
        takes at most ``stop_timeout_s`` (the end-of-run evaluation is skipped when it would
        not fit); after a natural end (--steps, --duration) the bound is looser: 120 s, or
        twice what the start evaluation took (+ 30 s) where that is more — on a slow or busy
        CPU the end-of-run evaluation alone took longer than 120 s (measured: 113 s for the
        start's, a fixed 120 s bound then killed a finished run with status 1)."""
        t0 = time.monotonic()
        signalled = self.stop_reason == "signal"
        bound = stop_bound(signalled, self.opts.stop_timeout_s, self.loop.eval_time_s)
        guard = threading.Timer(bound - 0.5, _hard_exit, args=(bound,))
        guard.daemon = True
        guard.start()
        log.info("stopping (%s)", self.stop_reason)
        self.notifier.stopping(f"stopping: {self.stop_reason}")
        self.cpu.sample()  # the capture and live-view threads' CPU, before they end

        def left() -> float:
            return bound - (time.monotonic() - t0)

        try:
            self.pipeline.stop(timeout_s=min(2.0, bound / 4))
            if self.live is not None:  # before the summary and the stream
                self.live.stop(timeout_s=min(3.0, bound / 4))
            ok = self.loop.stop(timeout_s=max(1.0, left() - 2.5))
            if not ok and self.loop.alive:
                # returning would end the interpreter with the training thread inside torch,
                # which aborts the process (SIGABRT, "terminate called without an active
                # exception"); close the recording, then leave at once with status 1
                log.error("the training step did not finish within the %.0f s stop bound: "
                          "exiting without a shutdown checkpoint (latest.pt keeps the last "
                          "periodic one)", bound)
                self.stream.close(timeout_s=max(0.5, min(2.0, left() - 0.5)))
                _hard_exit(bound)
            # the start evaluation timed the same work; 1.5× for a busier machine
            fits = 1.5 * self.loop.eval_time_s + 2.0 < left()
            if self.loop.failed is None and ok and (fits or not signalled):
                self.result = self.loop.finish_summary()
            else:
                if ok and signalled and self.loop.start_metrics:
                    log.info("end-of-run evaluation skipped: it would not fit the %.0f s stop bound",
                             bound)
                self.result = self.loop.summary()
            self.stream.close(timeout_s=max(0.5, min(2.0, left() - 1.0)))
        finally:
            guard.cancel()
            self.notifier.close()
        self.result.update(self._counters())
        self.result["cpu_s"] = self.cpu.sample()  # None where per-thread times are unknown
        self.result["torch_threads"] = self.torch_threads
        self.result["live_view"] = self._live_mode()
        self.result["stop_reason"] = self.stop_reason
        self.result["started_from"] = self.started_from
        if self.writer is not None:
            self.result["recorded"] = self.writer.written
            self.result["record_duplicates"] = self.writer.duplicates
            self.result["recording_stopped"] = self.recording_stopped
        log.info("stopped in %.2f s", time.monotonic() - t0)
        failed = any(x is not None and x.failed is not None
                     for x in (self.loop, self.pipeline, self.stream, self.live))
        return 1 if failed or not ok else 0

    def _source_name(self) -> str:
        """What the run trains on, for its start-up line."""
        if self.opts.data_dir:
            n = len(getattr(self.pipeline.source, "paths", ()))
            return f"{n} recorded scene(s) in {self.opts.data_dir}"
        return f"{self.cfg.name} ({self.cfg.kind})"

    # -- reporting -----------------------------------------------------------------------------
    def _record(self, mv: Multiview) -> None:
        """``--record``: write the scene; a failed write (a full disk) stops the recording, once,
        with one warning, and fine-tuning carries on."""
        if self.recording_stopped:
            return
        try:
            self.writer.write(mv)
        except DataError as e:
            self.recording_stopped = str(e)
            log.warning("recording stopped, fine-tuning continues: %s", e)

    def _counters(self) -> dict[str, float]:
        out: dict[str, float] = {}
        out.update(self.pipeline.stats())
        out.update(self.buffer.stats())
        out.update(self.stream.stats())
        if self.live is not None:
            out.update(self.live.stats())
        return out

    def _live_mode(self) -> str:
        """How the live view runs, for the status line and the summary."""
        if self.live is None:
            return "off (no viewer sink)"
        if self.live.max_share is not None:
            return f"≤ {100 * self.live.max_share:.0f} % of the time"
        return f"≤ {self.live.rate_hz:g} Hz"

    def _source_status(self) -> str:
        """Where the scenes come from: the capture rate, or how far a --data folder was read."""
        p = self.pipeline.stats()
        if not self.opts.data_dir:
            return f"capture {p['capture_rate']:.1f} fps"
        n = int(p.get("source_scenes", 0))
        read = min(int(p.get("source_replayed", 0)), n)
        if p.get("source_done"):
            return f"scenes read {n}/{n} (source stopped)"
        if self.feed is not None and self.feed.refills:
            return f"scenes read {int(p.get('source_replayed', 0))} (1 more every " \
                   f"{self.feed.refill_every} steps)"
        return f"scenes read {read}/{n}"

    def _cpu_status(self) -> str:
        """Each thread group's share of the CPU the process used over about one log period."""
        now = self.cpu.sample()
        if now is None:
            return "CPU shares not measured on this platform"
        t = time.monotonic()
        self._cpu_hist.append((t, now))
        t0, before = self._cpu_hist[0]
        spent = sum(now.values()) - sum(before.values())
        if t - t0 <= 0 or spent <= 0:
            return "CPU -"
        cores = spent / (t - t0)
        return (f"CPU {cores:.1f} core(s): "
                + " ".join(f"{k} {100 * v:.0f}%" for k, v in shares(now, before).items()))

    def _status_line(self) -> str:
        st = self.loop.stats
        loss = st.last_loss.get("total")
        p = self.pipeline.stats()
        parts = [
            f"step {self.loop.trainer.step_count}",
            f"loss {loss:.4f}" if loss is not None else "loss -",
            f"{st.steps_per_s:.2f} steps/s",
            self._source_status(),
            f"buffer {len(self.buffer)}/{self.buffer.capacity}",
            f"skipped {st.skipped_steps}",
            f"rollbacks {st.rollbacks}",
            f"capture errors {int(p['capture_errors'])}",
            f"stream drops {self.stream.dropped}",
        ]
        if st.live_metrics:
            parts.append(f"EPE {st.live_metrics['epe']:.2f} px")
        parts.append(f"live view {self._live_mode()}")
        parts.append(self._cpu_status())
        return ", ".join(parts)

    def _report_status(self) -> None:
        self.notifier.status(self._status_line())
        p = self.pipeline.stats()
        b = self.buffer.stats()
        scalars = {
            "capture/fps": p["capture_rate"],
            "capture/skew_ms": p["skew_ms"],
            "capture/errors": p["capture_errors"],
            "drops/capture": p["dropped_before_rectify"] + p["dropped_before_buffer"],
            "drops/stream": float(self.stream.dropped),
            "drops/similar_scenes": b["buffer_skipped_similar"],
            "buffer/fill": b["buffer_fill"],
        }
        self.stream.submit(StreamFrame(step=self.loop.trainer.step_count, scalars=scalars))


def _proxy_annotator(tcfg):
    """The ring buffer's per-scene labels: the multiscopic SGBM proxy (online/proxy.py) at the
    network's disparity range, computed once per stored scene; None when the loss does not use
    it (``finetune.loss.w_proxy: 0``, the paper's loss). A rig with one side view gets its
    pair's left–right-checked map."""
    if tcfg.loss.w_proxy <= 0:
        return None
    from online.proxy import ProxyConfig, multiview_proxy

    cfg = ProxyConfig(max_disp=tcfg.net_preset().max_disp)
    return lambda mv: multiview_proxy(mv, cfg)


def stop_bound(signalled: bool, stop_timeout_s: float, eval_time_s: float) -> float:
    """Seconds the whole shutdown may take: ``stop_timeout_s`` after a signal (systemd's stop
    timeout waits); after a natural end at least 120 s and twice the start evaluation (+ 30 s),
    which the end of the run repeats."""
    if signalled:
        return stop_timeout_s
    return max(stop_timeout_s, 120.0, 2.0 * eval_time_s + 30.0)


def _hard_exit(bound: float) -> None:
    log.error("shutdown did not finish within %.1f s: exiting now", bound)
    logging.shutdown()
    os._exit(1)
