"""The live loop on the sim rig: training steps/s, inference latency, grab → Rerun latency.

Baseline in the same run: the same trainer stepping on buffer samples with nothing else running
(no capture thread, no streaming, no inference for the viewer). The live run is the daemon itself
(pipeline + fine-tuning thread + Rerun stream to an .rrd); the ratio live / isolated is what
capture and streaming cost the trainer on this machine.

End-to-end latency: ``time.monotonic_ns()`` at grab of the scene shown → the streaming thread's
log call for it, p50 / p95 / max, and split at each hand-over (grab → the live view holds the
decoded set; its inference and hand-over; waiting in the stream; colour maps, JPEG and the Rerun
calls). A save sink writes its chunks a batcher tick later (``rerun.flush_tick_s``); a live
viewer sink flushes each view frame as it is logged (``rerun.flush_views``), so the log call is
when the frame leaves for the viewer. The stream and live-view settings are the rig file's
(``rerun:``, ``finetune.live:``), with the sink forced to ``save``.

Recording size: .rrd bytes per minute of the run; ``rerun rrd verify`` on it, and whether
``rerun rrd stats`` calls it unoptimized. Run it with the machine as it is and say how loaded it
was: the JSON keeps the 1-minute load average at the end of the live run.

    python -m benchmarks.bench_live_loop [--quick] [--rig FILE] [--duration S] [--keep-rrd PATH]
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import shutil
import statistics
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks.common import report, time_it
from rig.malloc import keep_freed_memory

QUICK_RIG = {"width": 256, "height": 128, "crop": [64, 128], "batch": 1, "focal_px": 200.0}


def _rig(args):
    from rig.app.config import load_rig

    if args.rig:
        return load_rig(args.rig)
    cfg = load_rig(Path(__file__).resolve().parent.parent / "rig" / "examples" / "sim.yaml")
    if args.quick:
        q = QUICK_RIG
        cfg.rectify.width, cfg.rectify.height = q["width"], q["height"]
        cfg.finetune.train.crop, cfg.finetune.train.batch = tuple(q["crop"]), q["batch"]
        cfg.sim.focal_px = q["focal_px"]
    return cfg


def isolated(cfg, n_steps: int) -> dict[str, float]:
    """Trainer alone: step time on buffer samples, and full-frame inference time."""
    import torch

    from capture.factory import make_source
    from capture.ringbuffer import RingBuffer
    from online.finetune import predict_reference, to_tensors, torch_threads_for
    from online.trainer import Trainer

    torch.set_num_threads(torch_threads_for(cfg.finetune.loop, recorded=False))
    src = make_source(cfg, paced=False)
    src.open()
    first = src.capture()
    buf = RingBuffer(8, first.views, *first.size, with_gt=True, min_change=0)
    buf.push(first)
    for _ in range(7):
        buf.push(src.capture())
    trainer = Trainer(cfg.finetune.train)
    rng = np.random.default_rng(0)
    crop = tuple(cfg.finetune.train.crop)

    def step():
        trainer.step(to_tensors(buf.sample(cfg.finetune.train.batch, crop, rng)))

    st = time_it(step, repeat=n_steps, warmup=2)
    newest = buf.newest()
    inf = time_it(lambda: predict_reference(trainer, newest), repeat=max(3, n_steps // 2), warmup=1)
    return {"step_s": st["median_s"], "infer_s": inf["median_s"]}


def live(cfg, duration_s: float, keep_rrd: str | None = None) -> dict[str, object]:
    """The daemon in-process for ``duration_s``, streaming to an .rrd in a temp folder (copied
    to ``keep_rrd`` when given). Latency per shown set, split at each hand-over (s):
    ``to_show`` grab → the live view holds the decoded set; ``infer`` its inference, scoring
    and hand-over; ``in_stream`` waiting in the stream (rate limit, the thread's wake-up);
    ``log`` colour maps, JPEG encoding and the Rerun calls."""
    from online.liveview import LiveView
    from online.stream import RerunStream
    from rig.app.daemon import Daemon, DaemonOptions
    from rig.app.sdnotify import Notifier

    marks: dict[int, dict[str, int]] = {}  # grab_ns → hand-over name → monotonic ns
    real_show, real_submit, real_log = LiveView.show, RerunStream.submit, RerunStream._log_frame

    def show(self, mv):
        marks.setdefault(int(max(mv.timestamps_ns.values())), {})["show"] = time.monotonic_ns()
        real_show(self, mv)

    def submit(self, f):
        if f.grab_ns is not None and f.images and f.grab_ns in marks:
            marks[f.grab_ns]["submit"] = time.monotonic_ns()
        return real_submit(self, f)

    def log_frame(self, f):
        t0 = time.monotonic_ns()
        real_log(self, f)
        if f.grab_ns is not None and f.images and f.grab_ns in marks:
            marks[f.grab_ns].update(log0=t0, log1=self.last_log_ns)

    LiveView.show, RerunStream.submit, RerunStream._log_frame = show, submit, log_frame
    try:
        with tempfile.TemporaryDirectory(prefix="rigd-bench-") as tmp:
            cfg.finetune.loop.checkpoint_dir = str(Path(tmp) / "ck")
            rrd = Path(tmp) / "b.rrd"
            opts = DaemonOptions(duration_s=duration_s,
                                 stream=replace(cfg.rerun, sink="save", path=str(rrd),
                                                rotate_mb=None, rotate_minutes=None, keep=None))
            d = Daemon(cfg, opts, notifier=Notifier(None))
            t0 = time.monotonic()
            d.run(threading.Event())
            wall = time.monotonic() - t0
            rrd_bytes = rrd.stat().st_size
            verify, optimized = _rrd_verify(rrd), _rrd_stats(rrd)
            if keep_rrd:
                shutil.copy(rrd, keep_rrd)
    finally:
        LiveView.show, RerunStream.submit, RerunStream._log_frame = real_show, real_submit, real_log
    r = d.result
    times = list(d.loop.stats.step_times)
    rate = d.loop.stats.steps_per_s if len(times) > 2 else r["steps_run"] / wall
    marks = dict(sorted(marks.items()))  # grab order
    done = [m for g, m in marks.items() if "log1" in m and "submit" in m and g > 0]
    parts = {
        "total": [(m["log1"] - g) / 1e9 for g, m in marks.items() if m in done],
        "to_show": [(m["show"] - g) / 1e9 for g, m in marks.items() if m in done],
        "infer": [(m["submit"] - m["show"]) / 1e9 for m in done],
        "in_stream": [(m["log0"] - m["submit"]) / 1e9 for m in done],
        "log": [(m["log1"] - m["log0"]) / 1e9 for m in done],
    }
    latencies = parts["total"]
    return {
        "steps": r["steps_run"],
        "steps_per_s": rate,
        "capture_fps": r["capture_out"] / duration_s,  # setup time not counted
        "stream_frames": r["stream_logged"],
        "stream_dropped": r["stream_dropped_queue"] + r["stream_dropped_offline"],
        "e2e_median_s": statistics.median(latencies) if latencies else float("nan"),
        "e2e_p95_s": float(np.percentile(latencies, 95)) if latencies else float("nan"),
        "e2e_max_s": max(latencies) if latencies else float("nan"),
        "n_latency": len(latencies),
        "latencies_s": [round(x, 3) for x in latencies],  # in grab order
        "breakdown_median_s": {k: statistics.median(v) for k, v in parts.items() if v},
        "breakdown_p95_s": {k: float(np.percentile(v, 95)) for k, v in parts.items() if v},
        "live_infer_s": r.get("live_infer_s", float("nan")),
        "load_avg_1min": os.getloadavg()[0],
        "rrd_bytes": rrd_bytes,
        "rrd_mb_per_min": rrd_bytes / 1e6 / (wall / 60.0),
        "rrd_verify": verify,
        "rrd_optimized": optimized,
    }


def _rrd_verify(path: Path) -> str:
    """``rerun rrd verify`` on the recording: 'ok', or the failure text (or 'no rerun CLI')."""
    import subprocess

    from online.rerun_server import rerun_executable

    exe = rerun_executable()
    if exe is None:
        return "no rerun CLI"
    r = subprocess.run([exe, "rrd", "verify", str(path)], capture_output=True, text=True)
    return "ok" if r.returncode == 0 else (r.stdout + r.stderr).strip()[-200:]


def _rrd_stats(path: Path) -> str:
    """``rerun rrd stats`` on the recording: 'ok: N chunks, lower bound M' when it does not call
    the file unoptimized, 'unoptimized: …' when it does (or 'no rerun CLI')."""
    import subprocess

    from online.rerun_server import rerun_executable

    exe = rerun_executable()
    if exe is None:
        return "no rerun CLI"
    r = subprocess.run([exe, "rrd", "stats", str(path)], capture_output=True, text=True)
    text = r.stdout + r.stderr
    if r.returncode != 0:
        return text.strip()[-300:]
    bound = re.search(r"lower bound:\s*([\d ]+) chunks", text)
    eff = re.search(r"effective:\s*([\d ]+) chunks", text)
    counts = (f"{eff.group(1).replace(' ', '')} chunks, lower bound "
              f"{bound.group(1).replace(' ', '')}" if bound and eff else "no chunk analysis")
    return f"{'unoptimized' if 'unoptimized' in text else 'ok'}: {counts}"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small images, short run")
    ap.add_argument("--rig", help="rig file (default: rig/examples/sim.yaml)")
    ap.add_argument("--duration", type=float, help="live run length in s")
    ap.add_argument("--keep-rrd", metavar="PATH", help="copy the live run's .rrd here")
    a = ap.parse_args(argv)
    keep_freed_memory()  # the steps' freed memory stays for the next (rig/malloc.py)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    cfg = _rig(a)
    n_steps = 5 if a.quick else 10
    duration = a.duration or (20.0 if a.quick else 90.0)
    iso = isolated(cfg, n_steps)
    lv = live(cfg, duration, a.keep_rrd)
    size = f"{cfg.rectify.width}x{cfg.rectify.height}"
    crop = f"{cfg.finetune.train.crop[1]}x{cfg.finetune.train.crop[0]}"
    iso_rate = 1.0 / iso["step_s"]
    rows = [
        ["isolated trainer (baseline)", size, crop, cfg.finetune.train.batch, iso_rate, 1.0,
         iso["infer_s"], "", "", "", ""],
        ["live daemon (capture + stream)", size, crop, cfg.finetune.train.batch, lv["steps_per_s"],
         lv["steps_per_s"] / iso_rate, "", lv["e2e_median_s"], lv["e2e_p95_s"],
         lv["capture_fps"], lv["rrd_mb_per_min"]],
    ]
    report(
        "bench_live_loop_quick" if a.quick else "bench_live_loop",
        ["run", "image", "crop", "batch", "steps/s", "ratio vs isolated", "inference s",
         "grab→log median s", "grab→log p95 s", "capture fps", ".rrd MB/min"],
        rows,
        extra={"quick": a.quick, "duration_s": duration, "isolated": iso, "live": lv,
               "torch_threads": cfg.finetune.loop.torch_threads or 1,  # live: null is 1
               "settings": {"image": size, "live_scale": cfg.finetune.live.scale,
                            "rate_hz": cfg.rerun.rate_hz, "jpeg_quality": cfg.rerun.jpeg_quality,
                            "depth_width": cfg.rerun.depth_width}},
    )


if __name__ == "__main__":
    main()
