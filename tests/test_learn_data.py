"""Scene dataset (same crop window in every view, both layouts, faults) and metrics."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from capture.multiview import Multiview
from online.data import SceneDataset, collate
from online.metrics import disparity_metrics, mean_metrics
from rig.errors import DataError


def _mv(h=20, w=30, left_pos=-0.08):
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([xx * 8 % 256, yy * 12 % 256, (xx + yy) % 256], -1).astype(np.uint8)
    views = {"left": base, "center": (base + 1).astype(np.uint8), "right": (base + 2).astype(np.uint8)}
    gt = (xx + 100 * yy).astype(np.float32)
    occ = {"right": (xx > 25), "left": (xx < 3)}
    return Multiview(images=views, timestamps_ns={v: 0 for v in views},
                     positions_m={"left": left_pos, "center": 0.0, "right": 0.04},
                     rectified=True, gt_disparity=gt, occlusion=occ)


def test_random_crop_is_the_same_window_in_every_view():
    torch.manual_seed(0)
    ds = SceneDataset(scenes=[_mv()], crop=(8, 16))
    tops = set()
    for _ in range(10):
        it = ds[0]
        c, r, left = (it["images"][v] for v in ("center", "right", "left"))
        assert c.shape == (3, 8, 16)
        torch.testing.assert_close(r, c + 1 / 255, atol=1e-6, rtol=0)
        torch.testing.assert_close(left, c - 1 / 255, atol=1e-6, rtol=0)
        gt = it["disparity"][0]
        top, left0 = int(gt[0, 0]) // 100, int(gt[0, 0]) % 100
        tops.add((top, left0))
        # the window of the image matches the window of the ground truth and of the masks
        assert c[0, 0, 0].item() * 255 == pytest.approx((left0 * 8 % 256) + 1)
        assert it["occlusion"]["right"][0, 0, -1].item() == (left0 + 15 > 25)
    assert len(tops) > 3  # it is random
    assert it["scales"] == {"left": 2.0, "center": 1.0, "right": 1.0}


def test_collate_and_faults(tmp_path):
    ds = SceneDataset(scenes=[_mv(), _mv()], crop=(8, 16))
    b = collate([ds[0], ds[1]])
    assert b["images"]["center"].shape == (2, 3, 8, 16)
    assert b["scales"]["left"].tolist() == [2.0, 2.0]
    with pytest.raises(DataError, match="expected images of at least 32×16"):
        SceneDataset(scenes=[_mv()], crop=(32, 16))[0]
    with pytest.raises(DataError, match="expected recorded scenes"):
        SceneDataset([tmp_path])
    with pytest.raises(DataError, match="expected views"):
        SceneDataset(scenes=[_mv()], views=["center", "top"])[0]


def test_papers_layout_reads_as_left_center_right(tmp_path):
    scene = tmp_path / "SyntheData" / "0001"
    scene.mkdir(parents=True)
    for i, val in enumerate((10, 20, 30)):
        cv2.imwrite(str(scene / f"view{i}.png"), np.full((16, 24, 3), val, np.uint8))
    ds = SceneDataset([tmp_path])
    it = ds[0]
    assert ds.views == ["left", "center", "right"]
    assert it["images"]["center"].mean().item() == pytest.approx(20 / 255)
    assert it["scales"]["left"] == 1.0 and "disparity" not in it


def test_metrics_known_values():
    gt = np.full((2, 5), 10.0)
    pred = gt + np.array([[0.0, 0.6, 1.5, 2.5, 4.0], [0.0, 0.0, 0.0, 0.0, 0.0]])
    gt[1, 4] = 0.0  # unknown
    m = disparity_metrics(pred, gt)
    assert m["n"] == 9
    assert m["epe"] == pytest.approx(8.6 / 9)
    assert m["bad0.5"] == pytest.approx(400 / 9)
    assert m["bad1"] == pytest.approx(300 / 9)
    assert m["bad2"] == pytest.approx(200 / 9)
    assert m["d1"] == pytest.approx(100 / 9)  # 4 px > 3 px and > 5 % of 10
    occ = np.zeros((2, 5), bool)
    occ[0, 3:] = True
    m = disparity_metrics(pred, gt, occluded=occ)
    assert m["epe_occ"] == pytest.approx(3.25) and m["n_occ"] == 2
    assert mean_metrics([{"epe": 1.0, "n": 3}, {"epe": 3.0, "n": 1}])["epe"] == 2.0
    with pytest.raises(ValueError, match="expected the gt shape"):
        disparity_metrics(pred[:, :3], gt)
