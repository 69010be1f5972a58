"""Item 4 of issue 13: the sim draws a fresh seed per run unless the rig file sets one, records
it in each scene's meta.json, and `rigd capture` / `rigd calibrate --collect` never append a
frame identical to one already in their folder."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from calibration.board import parse_board
from calibration.collect import collect
from capture.recorder import SceneWriter, find_scenes
from rig.app.config import load_rig, parse_rig
from tests.conftest import REPO, make_multiview

SMALL_SIM = """kind: sim
sim: {{views: [left, center, right], n_surfaces: 2, supersample: 1{seed}}}
rectify: {{width: 64, height: 48}}
"""


def _rigd(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "rig.app.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


def test_unset_seed_is_drawn_fresh_and_a_set_one_kept():
    seeds = {parse_rig({"kind": "sim"}).sim.seed for _ in range(5)}
    assert len(seeds) > 1
    assert parse_rig({"kind": "sim"}).sim_seed_drawn
    cfg = parse_rig({"kind": "sim", "sim": {"seed": 7}})
    assert cfg.sim.seed == 7 and not cfg.sim_seed_drawn
    assert load_rig(None).sim_seed_drawn  # the built-in sim sets none


def test_writer_dedupe_skips_identical_scenes(tmp_path):
    w = SceneWriter(tmp_path)
    assert w.write(make_multiview(h=24, w=32, seed=1, seq=0)) is not None
    again = SceneWriter(tmp_path, dedupe=True)  # a second run into the same folder
    assert again.write(make_multiview(h=24, w=32, seed=1, seq=5)) is None
    assert again.write(make_multiview(h=24, w=32, seed=2, seq=6)) is not None
    assert again.write(make_multiview(h=24, w=32, seed=2, seq=7)) is None  # within the run too
    assert again.duplicates == 2 and len(find_scenes(tmp_path)) == 2
    (next(tmp_path.iterdir()) / "meta.json").write_text(  # an older meta.json without the hash
        json.dumps({k: v for k, v in json.loads((next(tmp_path.iterdir()) / "meta.json")
                                               .read_text()).items() if k != "center_hash"}))
    third = SceneWriter(tmp_path, dedupe=True)
    assert third.write(make_multiview(h=24, w=32, seed=1, seq=8)) is None
    assert third.write(make_multiview(h=24, w=32, seed=2, seq=9)) is None


def test_capture_twice_into_one_folder(tmp_path):
    """Without sim.seed two runs record different scenes, each with its seed in meta.json; with
    a fixed seed the second run's identical scenes are refused with a warning."""
    (tmp_path / "fresh.yaml").write_text(SMALL_SIM.format(seed=""))
    for _ in range(2):
        p = _rigd(tmp_path, "capture", "--rig", "fresh.yaml", "--out", "a", "--scenes", "2",
                  "--quiet")
        assert p.returncode == 0, p.stderr
        assert p.stderr.count("sim seed") == 1, p.stderr
    metas = [json.loads((s / "meta.json").read_text()) for s in find_scenes(tmp_path / "a")]
    assert len(metas) == 4 and len({m["center_hash"] for m in metas}) == 4
    assert len({m["extra"]["seed"] for m in metas}) == 2

    (tmp_path / "fixed.yaml").write_text(SMALL_SIM.format(seed=", seed: 3, drift_m_per_s: 0.0"))
    p = _rigd(tmp_path, "capture", "--rig", "fixed.yaml", "--out", "b", "--scenes", "1", "--quiet")
    assert p.returncode == 0, p.stderr
    assert "sim seed 3 (from the rig file)" in p.stderr
    p = _rigd(tmp_path, "capture", "--rig", "fixed.yaml", "--out", "b", "--duration", "1",
              "--quiet")
    assert p.returncode == 0, p.stderr
    assert p.stderr.count("identical to") == 1, p.stderr  # warned once, then counted
    assert "duplicate scene(s) not written" in p.stdout
    assert len(find_scenes(tmp_path / "b")) == 1


def test_collect_never_appends_identical_frames(tmp_path):
    cfg = parse_rig({"kind": "sim", "sim": {"output": "raw", "seed": 4, "raw_width": 320,
                                            "raw_height": 240}})
    board = parse_board("checkerboard:7x5:30")
    out = tmp_path / "board"
    n1 = collect(cfg, board, out, count=2, max_frames=40, progress=lambda s: None)
    files = sorted(out.glob("*/*.png"))
    assert n1 >= 1 and files
    # the same seed again: the same frames first; none of them is appended a second time
    collect(cfg, board, out, count=2, max_frames=40, progress=lambda s: None)
    from capture.recorder import image_hash, read_image_rgb
    hashes = [image_hash(read_image_rgb(f)) for f in sorted((out / "center").glob("*.png"))]
    assert len(hashes) == len(set(hashes)) and len(hashes) > n1
    assert np.all([f.exists() for f in files])
