"""A recording used as a camera source ends the run cleanly at its end (a summary line says
so), or loops when the rig file says ``loop: true`` on that camera; never a reopen loop."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from capture.camera import CameraConfig, RecordingEnded
from capture.opencv_camera import OpenCVCamera
from rig.errors import ConfigError
from tests.conftest import REPO
from tests.mocks.frames import decode_index, write_image_sequence


def test_the_end_of_a_recording_is_recording_ended_and_loop_comes_from_the_config(tmp_path):
    pattern = write_image_sequence(tmp_path / "seq", 3)
    with OpenCVCamera(CameraConfig(source=pattern), "center", pace=False) as cam:
        assert [decode_index(cam.read(3.0).image) for _ in range(3)] == [0, 1, 2]
        with pytest.raises(RecordingEnded, match="ended after 3 frames"):
            cam.read(3.0)
    with OpenCVCamera(CameraConfig(source=pattern, loop=True), "center", pace=False) as cam:
        assert [decode_index(cam.read(3.0).image) for _ in range(7)] == [0, 1, 2, 0, 1, 2, 0]


def test_loop_on_a_live_camera_is_refused():
    with pytest.raises(ConfigError, match=r"cameras\.left\.loop: only a recording"):
        OpenCVCamera(CameraConfig(source="/dev/video0", loop=True), "left")


def _rig(tmp: Path, n_frames: int, loop: bool) -> Path:
    lines = ["kind: multi-eye", "cameras:"]
    for v in ("left", "center", "right"):
        pattern = write_image_sequence(tmp / v, n_frames)
        lines += [f"  {v}:", f"    source: {pattern}", "    width: 64", "    height: 48",
                  "    fps: 20", f"    loop: {'true' if loop else 'false'}"]
    lines.append("max_skew_s: 0.03")
    rig = tmp / "rig.yaml"
    rig.write_text("\n".join(lines) + "\n")
    return rig


def _capture(tmp: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "rig.app.cli", "capture", "--quiet", *args],
                          cwd=tmp, env=env, capture_output=True, text=True, timeout=120)


def test_capture_forever_ends_cleanly_when_the_recording_ends(tmp_path):
    rig = _rig(tmp_path, 12, loop=False)
    p = _capture(tmp_path, "--rig", str(rig), "--out", "out", "--forever")
    assert p.returncode == 0, p.stderr
    assert "the recording ended" in p.stdout, p.stdout
    assert "reopen" not in p.stderr, p.stderr  # the end is not a device fault
    assert 0 < len(list((tmp_path / "out").iterdir())) <= 12


def test_a_looping_recording_plays_on(tmp_path):
    rig = _rig(tmp_path, 6, loop=True)
    p = _capture(tmp_path, "--rig", str(rig), "--out", "out", "--scenes", "10")
    assert p.returncode == 0, p.stderr
    # the later laps repeat the first: never written again, and after 50 identical captures in
    # a row the run stops instead of waiting forever for --scenes 10 distinct scenes
    assert "captured 6 scene(s)" in p.stdout and "recording ended" not in p.stdout, p.stdout
    assert "50 captures in a row were identical" in p.stdout, p.stdout
