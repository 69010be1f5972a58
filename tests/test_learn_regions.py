"""Region types: disjoint, covering the known pixels, and each where it should be."""

from __future__ import annotations

import numpy as np
import pytest

from online.regions import REGIONS, metrics_by_region, region_masks


def _scene():
    h, w = 60, 80
    rng = np.random.default_rng(0)
    img = np.full((h, w, 3), 128, np.uint8)
    img[:, :40] = rng.integers(0, 256, (h, 40, 3))  # textured left half, flat right half
    gt = np.full((h, w), 5.0, np.float32)
    gt[20:40, 10:30] = 12.0  # a near box in the textured half
    gt[0, 0] = 0.0  # unknown
    occ = np.zeros((h, w), bool)
    occ[20:40, 30:35] = True  # what the box hides in one side view
    return img, gt, occ


def test_regions_are_disjoint_and_cover_known_pixels():
    img, gt, occ = _scene()
    m = region_masks(img, gt, occ)
    assert set(m) == set(REGIONS)
    stack = np.stack([m[k] for k in REGIONS]).astype(int)
    assert (stack.sum(0) == (gt > 0)).all()


def test_each_region_lands_where_it_should():
    img, gt, occ = _scene()
    m = region_masks(img, gt, occ)
    assert m["occluded"][30, 32] and m["occluded"].sum() == occ.sum()
    assert m["edge"][30, 10] and m["edge"][20, 20] and not m["edge"][50, 20]
    assert m["low_texture"][50, 70] and not m["low_texture"][50, 10]
    assert m["textured"][50, 10] and not m["textured"][50, 70]


def test_metrics_by_region_separate_a_failure_in_one_region():
    img, gt, occ = _scene()
    m = region_masks(img, gt, occ)
    pred = gt.copy()
    pred[m["low_texture"]] += 3.0  # wrong only where there is no texture
    r = metrics_by_region(pred, gt, m)
    assert r["textured"]["epe"] == pytest.approx(0.0)
    assert r["low_texture"]["epe"] == pytest.approx(3.0)
    assert 0 < r["all"]["epe"] < 3.0
    with pytest.raises(ValueError, match="center"):
        region_masks(img[:10], gt)
