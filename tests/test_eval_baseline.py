"""The no-network multiscopic baseline (online/baseline.py) and ``rigd eval --method proxy``."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from capture.recorder import SceneWriter
from online.baseline import fill_holes, proxy_baseline
from online.proxy import sgbm_left
from online.sgbm import sgbm_disparity
from rig.app.cli import main

torch.set_num_threads(1)
sim = pytest.importorskip("capture.sim")
W, H, N = 128, 96, 4
MAX_DISP = 32  # what the proxy caps itself to at 128 px (a quarter of the width)


def _scene(seed: int):
    return sim.SimRig(sim.SimConfig(width=W, height=H, focal_px=0.875 * W, seed=seed,
                                    supersample=1)).render()


@pytest.fixture(scope="module")
def mvs():
    return [_scene(seed) for seed in range(N)]


@pytest.fixture(scope="module")
def scenes(mvs, tmp_path_factory):
    root = tmp_path_factory.mktemp("proxy_scenes")
    w = SceneWriter(root)
    for mv in mvs:
        w.write(mv)
    return root


def test_fill_holes_takes_the_background_and_covers_every_pixel():
    v = np.array([[0, 5, 0, 0, 3, 0],
                  [0, 0, 0, 0, 0, 0],  # no valid pixel: filled down its column
                  [7, 0, 0, 0, 0, 2]], np.float32)
    out = fill_holes(v, v > 0)
    # row 0: between 5 and 3 the smaller (the background); the ends take their one neighbour
    np.testing.assert_array_equal(out[0], [5, 5, 3, 3, 3, 3])
    np.testing.assert_array_equal(out[2], [7, 2, 2, 2, 2, 2])
    np.testing.assert_array_equal(out[1], np.minimum(out[0], out[2]))
    assert np.isfinite(out).all()
    np.testing.assert_array_equal(fill_holes(np.zeros((2, 3)), np.zeros((2, 3), bool)), 0.0)
    with pytest.raises(ValueError, match="one"):
        fill_holes(np.zeros((2, 3)), np.zeros((3, 2), bool))


def test_proxy_beats_sgbm_where_the_views_disagree_and_fills_everything(mvs):
    for mv in mvs:
        im, gt = mv.images, mv.gt_disparity
        d, keep = proxy_baseline({v: im[v] for v in ("left", "center", "right")},
                                 {"left": 1.0, "right": 1.0}, 64)
        assert d.shape == gt.shape and np.isfinite(d).all() and (d > 0).all()
        assert 0.3 < keep.mean() < 1.0  # a real hint with real holes
        dr = sgbm_disparity(im["center"], im["right"], MAX_DISP, fill=False)
        dl = sgbm_left(im["center"], im["left"], MAX_DISP)
        disagree = (gt > 0) & ~((dr > 0) & (dl > 0) & (np.abs(dr - dl) <= 1.0))
        assert disagree.mean() > 0.1
        sg = sgbm_disparity(im["center"], im["right"], MAX_DISP)
        err_p, err_s = np.abs(d - gt)[disagree], np.abs(sg - gt)[disagree]
        assert err_p.mean() < err_s.mean()
        assert (err_p > 2).mean() <= (err_s > 2).mean()


def test_on_a_pair_the_baseline_is_sgbm_left_right_check_plus_the_fill(mvs):
    im = mvs[0].images
    d, keep = proxy_baseline({"center": im["center"], "right": im["right"]}, {"right": 1.0}, 64)
    lr = sgbm_disparity(im["center"], im["right"], MAX_DISP, fill=False)
    np.testing.assert_array_equal(keep, lr > 0)
    np.testing.assert_allclose(d, sgbm_disparity(im["center"], im["right"], MAX_DISP))


def test_rigd_eval_method_proxy_scores_better_than_sgbm(scenes, tmp_path, capsys):
    jp, js = tmp_path / "proxy.json", tmp_path / "sgbm.json"
    assert main(["eval", "--data", str(scenes), "--method", "proxy", "--json", str(jp)]) == 0
    out = capsys.readouterr().out
    assert "method proxy" in out and "no network" in out and "epe_occ" in out
    assert main(["eval", "--data", str(scenes), "--method", "sgbm", "--max-disp", str(MAX_DISP),
                 "--json", str(js)]) == 0
    p, s = json.loads(jp.read_text()), json.loads(js.read_text())
    assert p["method"] == "proxy" and p["checkpoint"] is None and len(p["scenes"]) == N
    assert p["mean"]["epe"] < s["mean"]["epe"] and p["mean"]["bad2"] < s["mean"]["bad2"]
    # occluded in the right view: the left view still sees them, the pair alone cannot
    assert p["mean"]["epe_occ"] < 0.7 * s["mean"]["epe_occ"]
    for row in p["scenes"]:
        assert row["epe"] < 1.0 and np.isfinite(row["bad1"])
