"""Capture → rectify → ring buffer for three 1920×1080 MJPG streams at 30 fps, replayed.

The streams are recorded first: the sim rig's raw frames (its TRUE raw cameras: own intrinsics,
distortion, pose errors; rendered at 960×540 and upscaled ×2) written as one MJPG ``.avi`` per
view into a temporary folder. They are replayed through the real drivers — one
:class:`~capture.opencv_camera.OpenCVCamera` per view (paced at 30 fps on the monotonic clock
like a free-running camera, looping; MJPG kept compressed in OpenCV's raw mode), a
:class:`~capture.multieye.MultiEyeRig` pairing the grabs into sets on their timestamps — then the
daemon's :class:`~capture.pipeline.Pipeline` decodes the sets a consumer takes (views in
parallel, at the rectifier's decode scale) and rectifies them with a calibration made by the
calibration API from those true cameras (one remap per view straight to the working size) into
the :class:`~capture.ringbuffer.RingBuffer`.

Cases, each over a window after a warm-up: the buffer takes every set; the buffer takes
``--slow-hz`` sets/s (a trainer's pace) while a viewer pulls ``--view-hz`` sets/s through
:meth:`~capture.pipeline.Pipeline.newest`. Reported per case: sets/s per consumer, sets grabbed,
decoded and dropped (skew), skew mean/p95, cores in use (process CPU / wall) and process CPU per
delivered set. Baseline in the same run: bare full decode + remap, one thread, no driver
(``VideoCapture.read`` of the three files and ``cv2.remap`` with the same maps, as fast as it
goes) — the floor of the work per set; measured before and after the cases, averaged. Also the
bare floor with reduced-scale decode (``cv2.imdecode`` at the decode scale), for comparison.
``--busy N`` runs N busy-looping processes beside it (a loaded machine).

    python -m benchmarks.bench_pipeline [--quick] [--seconds S] [--size 640x360] [--busy 2]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from benchmarks.common import report
from calibration.calibfile import Calibration
from calibration.collinear import CameraGeometry
from calibration.pipeline import calibration_from_geometry
from calibration.rectify import Rectifier
from capture.camera import CameraConfig
from capture.decode import decode_jpeg
from capture.multieye import MultiEyeRig
from capture.opencv_camera import OpenCVCamera
from capture.pipeline import Pipeline
from capture.ringbuffer import RingBuffer
from capture.sim import SimConfig, SimRig

RAW = (1920, 1080)
RENDER = (960, 540)  # rendered size; upscaled ×2 to RAW
FPS = 30.0


# ---------------------------------------------------------------------------- recording

def record_streams(folder: Path, n_frames: int, seed: int = 5) -> tuple[dict[str, Path], SimRig]:
    """One MJPG .avi per view of ``n_frames`` raw sim frames at RAW size, 30 fps."""
    rig = SimRig(SimConfig(output="raw", raw_width=RENDER[0], raw_height=RENDER[1], seed=seed,
                           relayout_every=0, supersample=1))
    fourcc = cv2.VideoWriter_fourcc(*"MJPG")
    paths = {v: folder / f"{v}.avi" for v in rig.cfg.views}
    writers = {v: cv2.VideoWriter(str(p), fourcc, FPS, RAW) for v, p in paths.items()}
    if not all(w.isOpened() for w in writers.values()):
        raise RuntimeError("OpenCV cannot write MJPG .avi here (no video writer backend)")
    for _ in range(n_frames):
        mv = rig.capture()
        for v, w in writers.items():
            big = cv2.resize(mv.images[v], RAW, interpolation=cv2.INTER_LINEAR)
            w.write(cv2.cvtColor(big, cv2.COLOR_RGB2BGR))
    for w in writers.values():
        w.release()
    return paths, rig


def true_calibration(rig: SimRig, size: tuple[int, int]) -> Calibration:
    """Calibration of the sim's true raw cameras as seen at RAW size (×2 upscale: a source pixel
    centre u maps to 2u + 0.5), rectified collinearly to ``size`` (W, H)."""
    sx = RAW[0] / RENDER[0]
    cams = {}
    for v, c in rig.raw_cameras.items():
        K = c.K.astype(np.float64).copy()
        K[0, 0] *= sx
        K[1, 1] *= sx
        K[0, 2] = K[0, 2] * sx + (sx - 1) / 2
        K[1, 2] = K[1, 2] * sx + (sx - 1) / 2
        cams[v] = CameraGeometry(K, np.asarray(c.dist, np.float64), c.R, c.center_m, RAW)
    return calibration_from_geometry(cams, "center", size, 0.02, "sim-true-cameras", "bench-pipeline")


# ---------------------------------------------------------------------------- runs

def bare_decode_remap(paths: dict[str, Path], rect: Rectifier, n_sets: int) -> dict[str, float]:
    """Sets/s and CPU ms per set of read + remap of the three files on this thread alone."""
    caps = {v: cv2.VideoCapture(str(p)) for v, p in paths.items()}
    W, H = rect.size
    out = {v: np.empty((H, W, 3), np.uint8) for v in paths}
    dec = rem = 0.0

    def read(v):
        ok, img = caps[v].read()
        if not ok:  # end of the recording: rewind, as the looping replay does
            caps[v].set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, img = caps[v].read()
        return img

    for v in paths:  # warm-up
        rect.remap_view(v, read(v), out[v])
    c0, w0 = time.thread_time(), time.perf_counter()
    for _ in range(n_sets):
        for v in paths:
            t = time.thread_time()
            img = read(v)
            t2 = time.thread_time()
            m1, m2 = rect.maps[v]
            cv2.remap(img, m1, m2, cv2.INTER_LINEAR, dst=out[v], borderMode=cv2.BORDER_CONSTANT)
            t3 = time.thread_time()
            dec += t2 - t
            rem += t3 - t2
    cpu, wall = time.thread_time() - c0, time.perf_counter() - w0
    for c in caps.values():
        c.release()
    return {"sets_per_s": n_sets / wall, "cpu_ms_per_set": cpu / n_sets * 1e3,
            "decode_ms_per_set": dec / n_sets * 1e3, "remap_ms_per_set": rem / n_sets * 1e3}


def bare_reduced_decode_remap(paths: dict[str, Path], rect: Rectifier, n_sets: int) -> dict[str, float]:
    """Like :func:`bare_decode_remap`, with the JPEG bytes decoded by ``cv2.imdecode`` at the
    rectifier's decode scale and remapped with the scaled maps."""
    caps = {}
    for v, p in paths.items():
        caps[v] = cv2.VideoCapture(str(p))
        caps[v].set(cv2.CAP_PROP_FORMAT, -1)
    scale = rect.decode_scale
    W, H = rect.size
    out = {v: np.empty((H, W, 3), np.uint8) for v in paths}

    def read(v):
        ok, buf = caps[v].read()
        if not ok:
            caps[v].set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, buf = caps[v].read()
        return buf

    for v in paths:
        rect.remap_view(v, decode_jpeg(read(v), scale), out[v], scale)
    c0, w0 = time.thread_time(), time.perf_counter()
    for _ in range(n_sets):
        for v in paths:
            rect.remap_view(v, decode_jpeg(read(v), scale), out[v], scale)
    cpu, wall = time.thread_time() - c0, time.perf_counter() - w0
    for c in caps.values():
        c.release()
    return {"sets_per_s": n_sets / wall, "cpu_ms_per_set": cpu / n_sets * 1e3, "scale": scale}


def pipeline_run(paths: dict[str, Path], calib: Calibration, seconds: float, warmup_s: float,
                 take_hz: float | None, view_hz: float | None) -> dict:
    def make_camera(view: str, path: Path) -> OpenCVCamera:
        cfg = CameraConfig(source=str(path), width=RAW[0], height=RAW[1], fps=FPS, fourcc="MJPG")
        return OpenCVCamera(cfg, view, pace=True, loop=True)

    cams = {v: make_camera(v, p) for v, p in paths.items()}
    rig = MultiEyeRig(cams, baseline_m=0.04)
    W, H = calib.rectified_size
    # min_change 0: every set is stored (the replay loops a short, slowly drifting scene; the
    # near-duplicate skip would otherwise decide how much buffer work is measured)
    ring = RingBuffer(32, list(paths), H, W, min_change=0.0)
    pipe = Pipeline(rig, rectifier=Rectifier(calib), buffer=ring, size=(H, W), take_hz=take_hz)
    viewed = [0]
    stop = threading.Event()

    def viewer():
        seq = None
        while not stop.is_set():
            t = time.monotonic()
            mv = pipe.newest(after_seq=seq, timeout_s=1.0)
            if mv is not None:
                seq = mv.seq
                viewed[0] += 1
            stop.wait(max(0.0, 1.0 / view_hz - (time.monotonic() - t)))

    def snapshot():
        st = pipe.stats()
        cam = {v: c.stats for v, c in cams.items()}
        return {
            "wall": time.perf_counter(), "proc": time.process_time(),
            "sets": st["buffer_out"], "captured": st["capture_out"], "viewed": viewed[0],
            "decoded_sets": st["decoded_sets"],
            "grabbed": sum(s.grabbed for s in cam.values()),
            "skew_dropped": float(rig.skew.dropped),
            "drop_rect": st["dropped_before_rectify"], "drop_buf": st["dropped_before_buffer"],
            "skews": len(rig.skew.skews_ms),
        }

    pipe.start()
    vt = None
    if view_hz:
        vt = threading.Thread(target=viewer, daemon=True)
        vt.start()
    try:
        time.sleep(warmup_s)
        rig.skew.skews_ms.clear()
        a = snapshot()
        time.sleep(seconds)
        b = snapshot()
    finally:
        stop.set()
        if vt is not None:
            vt.join(2.0)
        stuck = pipe.stop()
    dt = b["wall"] - a["wall"]
    sets = b["sets"] - a["sets"]
    viewed_n = b["viewed"] - a["viewed"]
    delivered = max(sets + viewed_n, 1)
    skews = np.asarray(rig.skew.skews_ms, np.float64)
    proc = b["proc"] - a["proc"]
    return {
        "take_hz": take_hz, "view_hz": view_hz,
        "seconds": dt, "sets": sets, "sets_per_s": sets / dt, "viewed_per_s": viewed_n / dt,
        "captured_per_s": (b["captured"] - a["captured"]) / dt,
        "decoded_sets_per_s": (b["decoded_sets"] - a["decoded_sets"]) / dt,
        "grabs_per_s_per_camera": (b["grabbed"] - a["grabbed"]) / dt / len(paths),
        "skew_dropped": b["skew_dropped"] - a["skew_dropped"],
        "skew_mean_ms": float(skews.mean()) if skews.size else float("nan"),
        "skew_p95_ms": float(np.percentile(skews, 95)) if skews.size else float("nan"),
        "dropped_before_rectify": b["drop_rect"] - a["drop_rect"],
        "dropped_before_buffer": b["drop_buf"] - a["drop_buf"],
        "cpu_ms_per_delivered_set": proc / delivered * 1e3,
        "cores_in_use": proc / dt,
        "decode_scale": pipe.decode_scale,
        "buffer_bytes": ring.nbytes, "threads_stuck_at_stop": stuck,
    }


def busy_processes(n: int) -> list[subprocess.Popen]:
    """``n`` processes that spin a core each (stopped by the caller)."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short recording and windows")
    ap.add_argument("--seconds", type=float, default=None, help="measurement window per case (s)")
    ap.add_argument("--frames", type=int, default=None, help="frames per recorded stream")
    ap.add_argument("--size", default="640x360", help="rectified working WxH")
    ap.add_argument("--threads", type=int, default=1, help="cv2.setNumThreads (0 = default)")
    ap.add_argument("--slow-hz", type=float, default=2.0, help="the slow consumer's sets/s")
    ap.add_argument("--view-hz", type=float, default=0.0, help="a viewer's sets/s beside it (0: none)")
    ap.add_argument("--busy", type=int, default=0, help="busy-looping processes run beside it")
    a = ap.parse_args(argv)
    if a.threads > 0:
        cv2.setNumThreads(a.threads)
    W, H = (int(x) for x in a.size.split("x"))
    seconds = a.seconds or (5.0 if a.quick else 20.0)
    n_frames = a.frames or (6 if a.quick else 24)
    warm = 1.5 if a.quick else 3.0
    with tempfile.TemporaryDirectory(prefix="bench-pipeline-") as tmp:
        t0 = time.perf_counter()
        paths, rig = record_streams(Path(tmp), n_frames)
        rec_s = time.perf_counter() - t0
        mb = sum(p.stat().st_size for p in paths.values()) / 1e6
        calib = true_calibration(rig, (W, H))
        rect = Rectifier(calib)
        busy = busy_processes(a.busy)
        try:
            bare_before = bare_decode_remap(paths, rect, max(10, n_frames))
            reduced = bare_reduced_decode_remap(paths, rect, max(10, n_frames))
            every = pipeline_run(paths, calib, seconds, warm, None, None)
            slow = pipeline_run(paths, calib, seconds, warm, a.slow_hz, a.view_hz or None)
            bare_after = bare_decode_remap(paths, rect, max(10, n_frames))
        finally:
            for b in busy:
                b.kill()
                b.wait()
    # the machine is shared: the bare floor is measured before and after, and averaged
    bare = {k: (bare_before[k] + bare_after[k]) / 2 for k in bare_before}
    print(f"3 × {RAW[0]}x{RAW[1]} MJPG at {FPS:g} fps ({n_frames} frames looped, "
          f"{mb / len(paths):.2f} MB per stream, recorded in {rec_s:.1f} s) → rectify to {W}x{H} "
          f"→ ring buffer; decode scale 1/{every['decode_scale']}; OpenCV threads "
          f"{cv2.getNumThreads()}; {a.busy} busy process(es) beside it; window {seconds:g} s per case")
    floor = bare["cpu_ms_per_set"]
    rows = [
        ["baseline: bare full decode + remap (1 thread)", bare["sets_per_s"], "", floor, 1.0,
         "", "", ""],
        [f"  bare decode at 1/{reduced['scale']} + remap (1 thread)", reduced["sets_per_s"], "",
         reduced["cpu_ms_per_set"], reduced["cpu_ms_per_set"] / floor, "", "", ""],
    ]
    for name, r in (("pipeline: buffer takes every set", every),
                    (f"pipeline: buffer takes {a.slow_hz:g}/s"
                     + (f", viewer {a.view_hz:g}/s" if a.view_hz else ""), slow)):
        rows.append([name, r["sets_per_s"], r["viewed_per_s"], r["cpu_ms_per_delivered_set"],
                     r["cpu_ms_per_delivered_set"] / floor, r["cores_in_use"],
                     r["skew_mean_ms"], r["skew_p95_ms"]])
    report("bench_pipeline" + (f"_busy{a.busy}" if a.busy else ""), ["case", "buffer sets/s", "viewer sets/s", "CPU ms/delivered set",
                              "CPU ratio to bare", "cores in use", "skew mean ms", "skew p95 ms"],
           rows,
           {"raw_size": list(RAW), "fps": FPS, "working_size": [W, H], "frames": n_frames,
            "busy_processes": a.busy, "bare": bare, "bare_before": bare_before,
            "bare_after": bare_after, "bare_reduced": reduced, "every_set": every,
            "slow_consumer": slow,
            # the keys make_results reads (the every-set case)
            "pipeline": {"sets_per_s": every["sets_per_s"],
                         "cpu_ms_per_set": {"process total": every["cpu_ms_per_delivered_set"]}}})
    for name, r in (("every set", every), ("slow consumer", slow)):
        print(f"{name}: grabbed {r['grabs_per_s_per_camera']:.1f}/s per camera, paired "
              f"{r['captured_per_s']:.1f} sets/s, decoded {r['decoded_sets_per_s']:.1f} sets/s; "
              f"dropped {r['skew_dropped']:.0f} for skew, {r['dropped_before_rectify']:.0f} "
              f"undecoded before rectify, {r['dropped_before_buffer']:.0f} before the buffer")


if __name__ == "__main__":
    main()
