"""Rectify stage cost for a 1920×1080 triplet against the bare cv2.remap calls it is made of.

Rows (same run, same maps, same frames):
- baseline: three bare ``cv2.remap`` calls with the stage's CV_16SC2 maps into preallocated
  buffers — the floor the stage cannot beat;
- the stage: ``Rectifier(calib)(multiview)`` — checks, one remap per view into pooled output
  arrays (each result is dropped before the next call, so the pool recycles), a new Multiview;
- the stage without the pool (``pool_size=0``: fresh output arrays per call);
- for context: the same remap with float (CV_32FC1) maps, and the two-step alternative the stage
  avoids (full-size undistort + rectify, then crop + resize).

OpenCV runs on one thread by default (DESIGN: ~21 ms per 1080p remap on one core);
``--threads 0`` leaves OpenCV's default.

    python -m benchmarks.bench_rectify [--quick] [--size 640x360] [--threads 1] [--repeats N]
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from benchmarks.common import report, time_it
from calibration.calibfile import Calibration
from calibration.collinear import CameraGeometry
from calibration.pipeline import calibration_from_geometry
from calibration.rectify import Rectifier
from capture.multiview import Multiview

RAW = (1920, 1080)


def _calibration(size: tuple[int, int]) -> Calibration:
    """An IMX322-like triplet: f ≈ 1450 px, barrel distortion, ~1° rotation errors, 40 mm apart."""
    rng = np.random.default_rng(0)
    cams = {}
    for v, x in (("left", -0.04), ("center", 0.0), ("right", 0.04)):
        f = 1450 * (1 + rng.uniform(-0.02, 0.02))
        K = np.array([[f, 0, 959.5 + rng.uniform(-20, 20)], [0, f, 539.5 + rng.uniform(-20, 20)],
                      [0, 0, 1]])
        R, _ = cv2.Rodrigues(np.deg2rad(rng.uniform(-1, 1, 3)))
        cams[v] = CameraGeometry(K, np.array([-0.08, 0.03, 0, 0, 0]), R, np.array([x, 0, 0]), RAW)
    return calibration_from_geometry(cams, "center", size, 0.02, "checkerboard:9x6:25", "bench")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few repeats")
    ap.add_argument("--size", default="640x360", help="rectified working WxH")
    ap.add_argument("--threads", type=int, default=1, help="cv2.setNumThreads (0 = default)")
    ap.add_argument("--repeats", type=int, default=None, help="interleaved rounds (default 30)")
    a = ap.parse_args(argv)
    if a.threads > 0:
        cv2.setNumThreads(a.threads)
    W, H = (int(x) for x in a.size.split("x"))
    reps = a.repeats or (5 if a.quick else 30)
    calib = _calibration((W, H))
    rng = np.random.default_rng(1)
    frames = {v: rng.integers(0, 256, (RAW[1], RAW[0], 3), dtype=np.uint8) for v in calib.views}
    mv = Multiview(images=frames, timestamps_ns={v: 0 for v in frames},
                   positions_m={v: 0.0 for v in frames}, rig_kind="multi-eye")

    stage = Rectifier(calib)
    fresh = Rectifier(calib, pool_size=0)
    bufs = {v: np.empty((H, W, 3), np.uint8) for v in calib.views}

    def bare():
        for v in calib.views:
            m1, m2 = stage.maps[v]
            cv2.remap(frames[v], m1, m2, cv2.INTER_LINEAR, dst=bufs[v],
                      borderMode=cv2.BORDER_CONSTANT)

    fmaps = {}
    for v in calib.views:
        c = calib.cameras[v]
        fmaps[v] = cv2.initUndistortRectifyMap(c.K, c.dist, c.R, calib.K_rect, (W, H),
                                               cv2.CV_32FC1)

    def bare_float():
        for v in calib.views:
            cv2.remap(frames[v], *fmaps[v], cv2.INTER_LINEAR, dst=bufs[v])

    # Two steps: rectify at full size with a full-size K, then crop + resize to the working size.
    s = W / calib.crop[2]
    K_full = calib.K_rect.copy()
    K_full[:2] /= s  # same crop, native scale
    full_size = (int(round(calib.crop[2])), int(round(calib.crop[3])))
    two = {}
    for v in calib.views:
        c = calib.cameras[v]
        two[v] = cv2.initUndistortRectifyMap(c.K, c.dist, c.R, K_full, full_size, cv2.CV_16SC2)

    def two_step():
        for v in calib.views:
            full = cv2.remap(frames[v], *two[v], cv2.INTER_LINEAR)
            cv2.resize(full, (W, H), dst=bufs[v], interpolation=cv2.INTER_AREA)

    # Interleaved (bare, stage, fresh, float in every round): on a shared machine the load
    # drifts, and the ratio must compare like with like.
    cases = {"bare": bare, "stage": lambda: stage(mv), "fresh": lambda: fresh(mv),
             "float": bare_float}
    times: dict[str, list[float]] = {k: [] for k in cases}
    for fn in cases.values():
        fn()  # warm-up
    for _ in range(reps):
        for k, fn in cases.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    med = {k: {"median_s": float(np.median(v)), "min_s": float(np.min(v))}
           for k, v in times.items()}
    t_bare, t_stage, t_fresh, t_float = med["bare"], med["stage"], med["fresh"], med["float"]
    t_two = time_it(two_step, max(3, reps // 3))
    base, base_min = t_bare["median_s"], t_bare["min_s"]

    def row(label, t):
        mn = t.get("min_s", t["median_s"])
        return [label, t["median_s"] * 1e3, t["median_s"] / base, mn * 1e3, mn / base_min]

    rows = [
        row("baseline: 3 bare cv2.remap, CV_16SC2 maps", t_bare),
        row("rectify stage: Rectifier(calib)(multiview)", t_stage),
        row("  stage without pool (fresh arrays per call)", t_fresh),
        row("context: 3 remap with float maps", t_float),
        row(f"context: two steps (remap {full_size[0]}x{full_size[1]} + resize)", t_two),
    ]
    print(f"rectify 3 × {RAW[0]}x{RAW[1]} → {W}x{H}, OpenCV threads {cv2.getNumThreads()}, "
          f"{reps} repeats")
    # On a shared machine the minimum over rounds is the cleaner estimate of the cost itself.
    report("bench_rectify", ["case", "median ms", "ratio", "min ms", "ratio of min"], rows,
           {"raw_size": list(RAW), "working_size": [W, H], "repeats": reps,
            "stage_over_bare": t_stage["median_s"] / base,
            "stage_over_bare_min": t_stage["min_s"] / base_min,
            "unpooled_stage_over_bare": t_fresh["median_s"] / base})


if __name__ == "__main__":
    main()
