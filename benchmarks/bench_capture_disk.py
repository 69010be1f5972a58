"""Capture-to-disk throughput of the scene recorder on sim scenes.

Baseline in the same run: the same PNG bytes written with plain ``open().write()`` and no fsync
or rename. The ratio is the price of crash safety (fsync of every file and of the folder).

    python -m benchmarks.bench_capture_disk [--quick] [--size 640x480]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from benchmarks.common import report
from capture.recorder import SceneWriter, encode_scene
from capture.sim import SimConfig, SimRig


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--size", default="640x480", help="WxH of the scenes")
    ap.add_argument("--dir", default=None, help="folder on the disk to measure (default: a temp folder)")
    a = ap.parse_args(argv)
    w, h = (int(x) for x in a.size.split("x"))
    n = 5 if a.quick else 20
    rig = SimRig(SimConfig(width=w, height=h, seed=1))
    t0 = time.perf_counter()
    scenes = [rig.capture() for _ in range(n)]
    render_s = (time.perf_counter() - t0) / n
    root = Path(tempfile.mkdtemp(dir=a.dir, prefix="rigd-bench-"))
    try:
        writer = SceneWriter(root / "atomic")
        t0 = time.perf_counter()
        for mv in scenes:
            writer.write(mv)
        atomic_s = (time.perf_counter() - t0) / n
        mb = writer.bytes_written / n / 1e6

        plain = root / "plain"
        plain.mkdir()
        t0 = time.perf_counter()
        for i, mv in enumerate(scenes):
            d = plain / str(i)
            d.mkdir()
            for name, data in encode_scene(mv):
                (d / name).write_bytes(data)
        plain_s = (time.perf_counter() - t0) / n
    finally:
        shutil.rmtree(root, ignore_errors=True)
    report(
        "bench_capture_disk",
        ["stage", "s/scene", "scenes/s", "MB/scene", "ratio_to_plain_write"],
        [
            ["sim render (ideal, 3 views + GT)", render_s, 1 / render_s, "", ""],
            ["same files, plain write (no fsync/rename)", plain_s, 1 / plain_s, "", 1.0],
            ["SceneWriter (atomic, fsync, GT+masks)", atomic_s, 1 / atomic_s, mb, atomic_s / plain_s],
        ],
        {"size": [h, w], "scenes": n},
    )


if __name__ == "__main__":
    main()
