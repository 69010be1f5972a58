"""Capture → rectify → ring buffer for three 1920×1080 MJPG streams at 30 fps, replayed.

The streams are recorded first: the sim rig's raw frames (its TRUE raw cameras: own intrinsics,
distortion, pose errors; rendered at 960×540 and upscaled ×2) written as one MJPG ``.avi`` per
view into a temporary folder. They are replayed through the real drivers — one
:class:`~capture.opencv_camera.OpenCVCamera` per view (paced at 30 fps on the monotonic clock
like a free-running camera, looping), a :class:`~capture.multieye.MultiEyeRig` pairing the
grabs into sets — then the daemon's :class:`~capture.pipeline.Pipeline` rectifies each set with a
calibration made by the calibration API from those true cameras
(:func:`calibration.collinear.collinear_rectify`, one remap per view straight to the working
size) and pushes it into the :class:`~capture.ringbuffer.RingBuffer`.

Measured over a window after a warm-up:
- sustained sets/s into the buffer, and what was dropped where (camera grabs not decoded, sets
  dropped for skew, hand-offs dropped between stages);
- CPU per stage, ms per set: each thread's own CPU clock (``time.thread_time``) read at its
  calls — camera readers (grab + decode + BGR→RGB, read at each ``grab()`` of the wrapped
  VideoCapture), the capture stage (pairing grabs into sets), rectify, buffer — and the whole
  process (``time.process_time``), as cores in use;
- baseline in the same run: bare decode + remap, one thread, no driver: ``VideoCapture.read`` of
  the three files and ``cv2.remap`` with the same maps, as fast as it goes — the floor of the
  work per set. Ratios: pipeline CPU per set / bare CPU per set, and pipeline sets/s / bare sets/s.

    python -m benchmarks.bench_pipeline [--quick] [--seconds S] [--size 640x360] [--threads 1]
"""

from __future__ import annotations

import argparse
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
from capture.multieye import MultiEyeRig
from capture.opencv_camera import OpenCVCamera, default_capture_factory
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


# ---------------------------------------------------------------------------- CPU probes

class CpuProbe:
    """Cumulative CPU seconds of the threads that call :meth:`mark`: each thread's own clock as
    last read (a camera's first grab runs on the opening thread, later ones on its reader, and a
    reopened camera gets a new reader thread)."""

    def __init__(self):
        self.by_thread: dict[int, float] = {}

    def mark(self) -> None:
        self.by_thread[threading.get_ident()] = time.thread_time()

    def reading(self) -> dict[int, float]:
        return dict(self.by_thread)


def cpu_between(a: dict[int, float], b: dict[int, float]) -> float:
    """CPU seconds spent between two readings (a thread new in ``b`` counts from 0)."""
    return sum(v - a.get(t, 0.0) for t, v in b.items())


class _TimedCapture:
    """A cv2.VideoCapture whose ``grab()`` marks the reader thread's CPU clock."""

    def __init__(self, cap, probe: CpuProbe):
        self._cap, self._probe = cap, probe

    def grab(self):
        self._probe.mark()
        return self._cap.grab()

    def __getattr__(self, name):
        return getattr(self._cap, name)


class _TimedSource:
    def __init__(self, source, probe: CpuProbe):
        self._s, self.probe = source, probe

    def open(self):
        self._s.open()

    def close(self):
        self._s.close()

    def capture(self):
        mv = self._s.capture()
        self.probe.mark()
        return mv

    def __getattr__(self, name):
        return getattr(self._s, name)


class _TimedCall:
    def __init__(self, fn, probe: CpuProbe):
        self._fn, self.probe = fn, probe

    def __call__(self, mv):
        out = self._fn(mv)
        self.probe.mark()
        return out


class _TimedBuffer:
    def __init__(self, buffer: RingBuffer, probe: CpuProbe):
        self.buffer, self.probe = buffer, probe
        self.height, self.width = buffer.height, buffer.width

    def push(self, mv) -> bool:
        ok = self.buffer.push(mv)
        self.probe.mark()
        return ok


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


def pipeline_run(paths: dict[str, Path], calib: Calibration, seconds: float,
                 warmup_s: float) -> dict:
    cam_probes = {v: CpuProbe() for v in paths}

    def make_camera(view: str, path: Path) -> OpenCVCamera:
        cfg = CameraConfig(source=str(path), width=RAW[0], height=RAW[1], fps=FPS, fourcc="MJPG")

        def factory(source, api, params):
            return _TimedCapture(default_capture_factory(source, api, params), cam_probes[view])

        return OpenCVCamera(cfg, view, capture_factory=factory, pace=True, loop=True)

    cams = {v: make_camera(v, p) for v, p in paths.items()}
    rig = MultiEyeRig(cams, baseline_m=0.04)
    W, H = calib.rectified_size
    probes = {"capture": CpuProbe(), "rectify": CpuProbe(), "buffer": CpuProbe()}
    # min_change 0: every set is stored (the replay loops a short, slowly drifting scene; the
    # near-duplicate skip would otherwise decide how much buffer work is measured)
    ring = RingBuffer(32, list(paths), H, W, min_change=0.0)
    pipe = Pipeline(_TimedSource(rig, probes["capture"]),
                    rectifier=_TimedCall(Rectifier(calib), probes["rectify"]),
                    buffer=_TimedBuffer(ring, probes["buffer"]), size=(H, W))

    def snapshot():
        st = pipe.stats()
        cam = {v: c.stats for v, c in cams.items()}
        return {
            "wall": time.perf_counter(), "proc": time.process_time(),
            "sets": st["buffer_out"], "captured": st["capture_out"],
            "cpu": {k: p.reading() for k, p in probes.items()},
            "cam_cpu": {v: p.reading() for v, p in cam_probes.items()},
            "grabbed": sum(s.grabbed for s in cam.values()),
            "decoded": sum(s.decoded for s in cam.values()),
            "skew_dropped": float(rig.skew.dropped),
            "drop_rect": st["dropped_before_rectify"], "drop_buf": st["dropped_before_buffer"],
            "threads": threading.active_count(),
        }

    pipe.start()
    try:
        time.sleep(warmup_s)
        a = snapshot()
        time.sleep(seconds)
        b = snapshot()
    finally:
        stuck = pipe.stop()
    dt = b["wall"] - a["wall"]
    sets = b["sets"] - a["sets"]
    per_set = max(sets, 1)
    stage_ms = {k: cpu_between(a["cpu"][k], b["cpu"][k]) / per_set * 1e3 for k in probes}
    cam_ms = sum(cpu_between(a["cam_cpu"][v], b["cam_cpu"][v]) for v in paths) / per_set * 1e3
    proc_ms = (b["proc"] - a["proc"]) / per_set * 1e3
    return {
        "seconds": dt, "sets": sets, "sets_per_s": sets / dt,
        "captured_per_s": (b["captured"] - a["captured"]) / dt,
        "grabs_per_s_per_camera": (b["grabbed"] - a["grabbed"]) / dt / len(paths),
        "decoded_per_s_per_camera": (b["decoded"] - a["decoded"]) / dt / len(paths),
        "skew_dropped": b["skew_dropped"] - a["skew_dropped"],
        "dropped_before_rectify": b["drop_rect"] - a["drop_rect"],
        "dropped_before_buffer": b["drop_buf"] - a["drop_buf"],
        "cpu_ms_per_set": {"camera readers (grab + decode + RGB)": cam_ms, **stage_ms,
                           "process total": proc_ms},
        "cores_in_use": (b["proc"] - a["proc"]) / dt,
        "buffer_bytes": ring.nbytes, "threads_stuck_at_stop": stuck,
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short recording and window")
    ap.add_argument("--seconds", type=float, default=None, help="measurement window (s)")
    ap.add_argument("--frames", type=int, default=None, help="frames per recorded stream")
    ap.add_argument("--size", default="640x360", help="rectified working WxH")
    ap.add_argument("--threads", type=int, default=1, help="cv2.setNumThreads (0 = default)")
    a = ap.parse_args(argv)
    if a.threads > 0:
        cv2.setNumThreads(a.threads)
    W, H = (int(x) for x in a.size.split("x"))
    seconds = a.seconds or (4.0 if a.quick else 20.0)
    n_frames = a.frames or (6 if a.quick else 24)
    with tempfile.TemporaryDirectory(prefix="bench-pipeline-") as tmp:
        t0 = time.perf_counter()
        paths, rig = record_streams(Path(tmp), n_frames)
        rec_s = time.perf_counter() - t0
        mb = sum(p.stat().st_size for p in paths.values()) / 1e6
        calib = true_calibration(rig, (W, H))
        rect = Rectifier(calib)
        bare_before = bare_decode_remap(paths, rect, max(10, n_frames))
        live = pipeline_run(paths, calib, seconds, warmup_s=1.5 if a.quick else 3.0)
        bare_after = bare_decode_remap(paths, rect, max(10, n_frames))
    # the machine is shared: the bare floor is measured before and after, and averaged
    bare = {k: (bare_before[k] + bare_after[k]) / 2 for k in bare_before}
    print(f"3 × {RAW[0]}x{RAW[1]} MJPG at {FPS:g} fps ({n_frames} frames looped, "
          f"{mb / len(paths):.2f} MB per stream, recorded in {rec_s:.1f} s) → rectify to {W}x{H} "
          f"→ ring buffer; OpenCV threads {cv2.getNumThreads()}; window {live['seconds']:.1f} s")
    cpu = live["cpu_ms_per_set"]
    rows = [
        ["baseline: bare read + remap (1 thread, as fast as it goes)", bare["sets_per_s"],
         bare["cpu_ms_per_set"], 1.0, ""],
        ["  of which JPEG decode (VideoCapture.read)", "", bare["decode_ms_per_set"],
         bare["decode_ms_per_set"] / bare["cpu_ms_per_set"], ""],
        ["  of which remap", "", bare["remap_ms_per_set"],
         bare["remap_ms_per_set"] / bare["cpu_ms_per_set"], ""],
        ["pipeline: cameras → multi-eye → rectify → buffer", live["sets_per_s"],
         cpu["process total"], cpu["process total"] / bare["cpu_ms_per_set"],
         live["sets_per_s"] / bare["sets_per_s"]],
    ]
    for k, v in cpu.items():
        if k != "process total":
            rows.append([f"  stage: {k}", "", v, v / bare["cpu_ms_per_set"], ""])
    report("bench_pipeline", ["case", "sets/s", "CPU ms/set", "CPU ratio to bare",
                              "rate ratio to bare"], rows,
           {"raw_size": list(RAW), "fps": FPS, "working_size": [W, H], "frames": n_frames,
            "bare": bare, "bare_before": bare_before, "bare_after": bare_after, "pipeline": live})
    print(f"pipeline: {live['sets_per_s']:.1f} sets/s of {FPS:g} offered; cameras grabbed "
          f"{live['grabs_per_s_per_camera']:.1f}/s and decoded {live['decoded_per_s_per_camera']:.1f}/s "
          f"each; dropped: {live['skew_dropped']:.0f} sets for skew, "
          f"{live['dropped_before_rectify']:.0f} before rectify, "
          f"{live['dropped_before_buffer']:.0f} before the buffer; "
          f"{live['cores_in_use']:.2f} cores in use")


if __name__ == "__main__":
    main()
