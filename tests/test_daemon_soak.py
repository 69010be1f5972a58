"""Bounded soak (20 s here; `RIGD_SOAK_S` for a longer one): the daemon's memory stays flat once
warm, and every thread it started is gone after shutdown."""

from __future__ import annotations

import os
import threading
import time

from online.stream import StreamConfig
from rig.app.config import load_rig
from rig.app.daemon import Daemon, DaemonOptions
from rig.app.sdnotify import Notifier
from tests.daemon_util import tiny_rig

SOAK_S = float(os.environ.get("RIGD_SOAK_S", "20"))
WARM_S = min(5.0, SOAK_S / 4)  # after the 3rd step
GROWTH_LIMIT_MB = 30.0  # generous against allocator noise; a per-step leak of a 64×128 scene
# set (≈100 kB) over ~150 steps, or of a logged frame per second, exceeds it


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def test_soak_flat_memory_and_no_thread_leak(tmp_path):
    cfg = load_rig(tiny_rig(tmp_path, checkpoint_every=20))
    cfg.buffer_capacity = 16
    cfg.finetune.loop.show_every, cfg.finetune.loop.guard_every = 3, 10
    opts = DaemonOptions(
        duration_s=SOAK_S,
        stream=StreamConfig(sink="save", path=str(tmp_path / "soak.rrd")),
    )
    threads_before = {t.ident for t in threading.enumerate()}
    samples: list[tuple[float, float]] = []  # (s since the 3rd training step, RSS MB)
    done = threading.Event()
    d = None

    def sample():
        t_warm = None
        while not done.wait(0.5):
            if d is not None and d.stop_reason:
                return  # shutdown began: its one-off work (final evaluation) is not the soak
            if t_warm is None:
                if d is None or d.loop is None or d.loop.stats.steps_run < 3:
                    continue
                t_warm = time.monotonic()  # warm: trainer, buffer, stream all running
            samples.append((time.monotonic() - t_warm, _rss_mb()))

    d = Daemon(cfg, opts, notifier=Notifier(None))
    sampler = threading.Thread(target=sample)
    sampler.start()
    rc = d.run(threading.Event())
    done.set()
    sampler.join()
    assert rc == 0
    assert d.result["steps_run"] >= 5 and d.result["capture_out"] >= 20

    end = samples[-1][0]
    warm = [m for t, m in samples if WARM_S <= t <= WARM_S + 3]
    late = [m for t, m in samples if t >= end - 3]
    assert warm and late
    growth = max(late) - max(warm)
    print(f"soak {SOAK_S:.0f} s: {d.result['steps_run']} steps, RSS {max(warm):.0f} → "
          f"{max(late):.0f} MB; trajectory {[round(m) for _, m in samples]}")
    assert growth < GROWTH_LIMIT_MB, f"RSS grew {growth:.1f} MB from {max(warm):.0f} MB"

    time.sleep(0.2)
    leaked = [t.name for t in threading.enumerate() if t.ident not in threads_before and t.is_alive()]
    assert leaked == []
    assert d.pipeline.threads_alive() == 0 and not d.loop.alive
