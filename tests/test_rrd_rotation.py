"""Item 9 of issue 13: a ``--rerun save`` recording rotates (rerun.rotate_mb / rotate_minutes)
and keeps the newest ``rerun.keep`` files, each a complete recording."""

from __future__ import annotations

import re
import shutil
import subprocess

import numpy as np
import pytest

from online.rrd_rotation import RotatingFile
from online.stream import RerunStream, StreamConfig, StreamFrame
from rig.app.config import parse_rig
from rig.errors import ConfigError
from tests.waiting import wait_until


def test_rotation_keys_in_the_rig_file():
    cfg = parse_rig({"rerun": {"sink": "save", "rotate_mb": 500, "keep": 48}}).rerun
    assert cfg.rotate_mb == 500 and cfg.keep == 48 and cfg.rotate_minutes is None
    with pytest.raises(ConfigError, match=r"^rerun.keep: only applies to rotated recordings"):
        parse_rig({"rerun": {"sink": "save", "keep": 3}})
    with pytest.raises(ConfigError, match=r"^rerun.rotate_mb: expected a positive number"):
        parse_rig({"rerun": {"rotate_mb": 0}})


def test_numbering_continues_and_keep_prunes(tmp_path):
    for i in (1, 2, 7):
        (tmp_path / f"rec-{i:04d}.rrd").write_bytes(b"x")
    (tmp_path / "rec-other.rrd").write_bytes(b"x")  # not of the series: never touched
    r = RotatingFile(tmp_path / "rec.rrd", rotate_mb=1, rotate_minutes=None, keep=2)
    assert r.next().name == "rec-0008.rrd"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec-0007.rrd", "rec-other.rrd"]
    assert not r.due()  # not created yet / small


def test_save_rotates_past_a_tiny_size_and_keeps_the_newest(tmp_path):
    cfg = StreamConfig(sink="save", path=str(tmp_path / "soak.rrd"), rotate_mb=0.05, keep=3,
                       rate_hz=0, flush_tick_s=0.05, flush_bytes=16 << 10, side_every_s=0)
    stream = RerunStream(cfg).start()
    rng = np.random.default_rng(0)
    step = [0]

    def rotated_enough() -> bool:
        step[0] += 1
        img = rng.integers(0, 255, (96, 128, 3), dtype=np.uint8)  # noise: large JPEGs
        stream.submit(StreamFrame(step=step[0], images={"center": img},
                                  disparity=rng.random((96, 128), dtype=np.float32) * 30,
                                  focal_px=100.0, baseline_m=0.04, scalars={"loss/total": 1.0}))
        return stream._rotation.rotations >= 5

    try:
        assert wait_until(rotated_enough, poll_s=0.02)
    finally:
        stream.close()
    files = sorted(tmp_path.glob("soak-*.rrd"))
    assert len(files) == 3, files
    assert all(re.fullmatch(r"soak-\d{4}\.rrd", f.name) for f in files)
    assert not (tmp_path / "soak.rrd").exists()
    assert stream.errors == 0
    rerun_bin = shutil.which("rerun")
    if rerun_bin is None:
        pytest.skip("no rerun binary to verify the files with")
    for f in files:
        p = subprocess.run([rerun_bin, "rrd", "verify", str(f)], capture_output=True, text=True,
                           timeout=120)
        assert p.returncode == 0, (f, p.stdout, p.stderr)


def test_finetune_rerun_save_rotates_with_the_rig_files_settings(tmp_path):
    """CLI level: `rigd finetune --rerun save FILE` keeps the rig file's rotation keys, moves to
    NAME-0002.rrd … as each file fills, keeps the newest `keep`, and exits 0 on SIGTERM."""
    import signal

    import yaml

    from benchmarks.faultkit import Child
    from tests.daemon_util import tiny_rig

    rig_path = tiny_rig(tmp_path)
    rig = yaml.safe_load(rig_path.read_text())
    rig["rerun"] = {"sink": "none", "rotate_mb": 0.03, "keep": 2, "rate_hz": 0,
                    "flush_tick_s": 0.05, "flush_bytes": 16 << 10, "side_every_s": 0}
    rig_path.write_text(yaml.safe_dump(rig))
    rec = tmp_path / "rec"
    rec.mkdir()
    with Child(["finetune", "--live", "--rig", rig_path, "--rerun", "save", rec / "run.rrd",
                "--log-level", "info"]) as c:
        c.wait_line(r"recording to \S+run-0001\.rrd \(rotating: a new file every 0.03 MB, "
                    r"keeping the newest 2\)", 120)
        c.wait_line(r"recording to \S+run-0004\.rrd \(file 4 of this run\)", 120)
        c.proc.send_signal(signal.SIGTERM)
        assert c.finish(120) == 0, c.lines[-5:]
    files = sorted(f.name for f in rec.iterdir())
    assert len(files) == 2 and all(re.fullmatch(r"run-\d{4}\.rrd", f) for f in files), files
    assert files[0] >= "run-0003.rrd", files  # the oldest were pruned
    rerun_bin = shutil.which("rerun")
    if rerun_bin is None:
        pytest.skip("no rerun binary to verify the files with")
    for f in files:
        p = subprocess.run([rerun_bin, "rrd", "verify", str(rec / f)], capture_output=True,
                           text=True, timeout=120)
        assert p.returncode == 0, (f, p.stdout, p.stderr)
