"""`rigd capture` end to end on the sim rig: scenes land, read back, carry true ground truth,
and no interruption (SIGTERM, kill -9) or bad argument leaves a broken scene or a traceback."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture.recorder import find_scenes, read_scene

REPO = Path(__file__).resolve().parent.parent
SMALL_RIG = "kind: sim\nrectify: {width: 160, height: 120}\nsim: {focal_px: 140.0, seed: 3}\n"


def rigd(*args, timeout=120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "rig", *args], cwd=REPO, capture_output=True, text=True, timeout=timeout, **kw
    )


def _warp_error(mv, view: str, offset: float) -> float:
    """Mean |I_c − I_k(u ∓ D·s_k)| over non-occluded, in-frame center pixels (grey levels)."""
    h, w = mv.size
    d = mv.gt_disparity + offset
    sign = -1.0 if view == "right" else 1.0
    xs = np.arange(w, dtype=np.float32)[None, :] + sign * d * mv.scale(view)
    ys = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w))
    warped = cv2.remap(mv.images[view].astype(np.float32), xs.astype(np.float32), ys.astype(np.float32), cv2.INTER_LINEAR)
    ok = ~mv.occlusion[view] & (xs >= 0) & (xs <= w - 1) & (mv.gt_disparity > 0)
    return float(np.abs(warped - mv.images["center"].astype(np.float32))[ok].mean())


@pytest.fixture
def small_rig(tmp_path) -> Path:
    f = tmp_path / "rig.yaml"
    f.write_text(SMALL_RIG)
    return f


def test_default_sim_rig_says_so_and_writes_true_scenes(tmp_path):
    out = tmp_path / "scenes"
    r = rigd("capture", "--out", str(out), "--scenes", "2", "--quiet")
    assert r.returncode == 0, r.stderr
    assert "built-in simulated rig" in r.stderr
    assert "captured 2 scene(s)" in r.stdout
    scenes = find_scenes(out)
    assert len(scenes) == 2
    mv = read_scene(scenes[0])
    assert mv.size == (480, 640) and mv.rig_kind == "sim" and mv.gt_disparity is not None
    for view in ("left", "right"):
        exact, off = _warp_error(mv, view, 0.0), _warp_error(mv, view, 1.0)
        assert exact < 6.0, (view, exact)
        assert off > 1.5 * exact, (view, exact, off)


def test_scenes_differ_over_time(tmp_path, small_rig):
    out = tmp_path / "s"
    assert rigd("capture", "--rig", str(small_rig), "--out", str(out), "--scenes", "2", "--quiet").returncode == 0
    a, b = (read_scene(p) for p in find_scenes(out))
    assert not np.array_equal(a.images["center"], b.images["center"])


@pytest.mark.parametrize(
    "args, message",
    [
        (["--scenes", "0"], "--scenes: expected a positive number of scenes, got 0"),
        (["--duration", "-1"], "--duration: expected a positive number of seconds"),
        (["--rig", "/nonexistent.yaml", "--scenes", "1"], "rig file '/nonexistent.yaml' not found"),
    ],
)
def test_bad_arguments_one_line(tmp_path, args, message):
    r = rigd("capture", "--out", str(tmp_path / "o"), *args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in r.stderr


def test_out_is_a_file(tmp_path):
    f = tmp_path / "f"
    f.write_text("")
    r = rigd("capture", "--out", str(f), "--scenes", "1")
    assert r.returncode == 2 and "is a file, not a folder" in r.stderr and "Traceback" not in r.stderr


def test_bad_rig_key(tmp_path):
    f = tmp_path / "rig.yaml"
    f.write_text("kind: sim\ncamreas: {}\n")
    r = rigd("capture", "--rig", str(f), "--out", str(tmp_path / "o"), "--scenes", "1")
    assert r.returncode == 2 and "camreas: unknown key (did you mean 'cameras'?)" in r.stderr


def _start(out: Path, rig: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "rig", "capture", "--rig", str(rig), "--out", str(out), "--scenes", "100000",
         "--quiet", "--log-level", "debug"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def _wait_written(proc: subprocess.Popen, n: int, timeout: float = 60.0) -> list[str]:
    """Read the log until n scenes were reported written; return their paths."""
    written, t0 = [], time.monotonic()
    while len(written) < n and time.monotonic() - t0 < timeout:
        line = proc.stderr.readline()
        if "scene written:" in line:
            written.append(line.rsplit("scene written:", 1)[1].strip())
    assert len(written) >= n, "capture did not report scenes in time"
    return written


def test_kill_9_never_leaves_a_half_scene(tmp_path, small_rig):
    out = tmp_path / "k"
    proc = _start(out, small_rig)
    reported = _wait_written(proc, 3)
    time.sleep(0.05)  # land the kill at an arbitrary point of the next write
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)
    proc.stderr.close()
    proc.stdout.close()
    scenes = find_scenes(out)
    assert {str(p) for p in scenes} >= set(reported)  # nothing reported is lost
    for p in scenes:
        mv = read_scene(p)  # every scene the reader accepts is complete
        assert mv.gt_disparity is not None and len(mv.views) == 3


def test_sigterm_finishes_and_exits_zero(tmp_path, small_rig):
    out = tmp_path / "t"
    proc = _start(out, small_rig)
    reported = _wait_written(proc, 2)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=10)
    assert proc.returncode == 0, stderr
    assert "stopped by SIGTERM" in stdout
    n = int(stdout.split("captured ", 1)[1].split(" ")[0])
    scenes = find_scenes(out)
    assert len(scenes) == n >= len(reported)
    assert not list(out.glob(".tmp-*"))
