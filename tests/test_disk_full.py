"""A full disk stops recording with one line, keeps every complete scene, and (inside the daemon)
lets fine-tuning carry on. On a real 3 MB tmpfs where this machine may mount one (root, as
.ci/run runs); skipped otherwise."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from capture.recorder import TMP_PREFIX, find_scenes, read_scene
from tests.conftest import REPO


@pytest.fixture
def full_disk(tmp_path):
    """A 3 MB tmpfs: room for one sim scene (≈ 2 MB), not two."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip() or r.returncode})")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def _rigd(*args, cwd):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "rig.app.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


def _complete_scenes(out: Path) -> list[Path]:
    assert not list(out.glob(TMP_PREFIX + "*")), "a half scene was left behind"
    scenes = find_scenes(out)
    for s in scenes:
        read_scene(s)  # every one kept is whole
    return scenes


def test_capture_stops_on_a_full_disk_keeping_complete_scenes(full_disk):
    out = full_disk / "scenes"
    r = _rigd("capture", "--out", str(out), "--scenes", "50", "--quiet", cwd=full_disk.parent)
    errors = [ln for ln in r.stderr.splitlines() if "error" in ln.lower()]
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and len(errors) == 1, r.stderr
    assert "disk full" in errors[0] and "are complete" in errors[0]
    assert "slower than the rig" not in r.stdout  # a full disk is not a slow one
    n = len(_complete_scenes(out))
    assert 1 <= n < 50 and f"captured {n} scene(s)" in r.stdout


def test_daemon_keeps_training_when_recording_fills_the_disk(full_disk):
    out = full_disk / "scenes"
    r = _rigd("finetune", "--live", "--steps", "2", "--rerun", "none", "--record", str(out),
              "--checkpoint-dir", str(full_disk.parent / "ck"), cwd=full_disk.parent)
    assert r.returncode == 0, r.stderr[-2000:]
    stopped = [ln for ln in r.stderr.splitlines() if "recording stopped" in ln]
    assert len(stopped) == 1 and "disk full" in stopped[0], r.stderr[-2000:]
    assert "fine-tuned 2 step(s)" in r.stdout and "recording stopped: disk full" in r.stdout
    _complete_scenes(out)
