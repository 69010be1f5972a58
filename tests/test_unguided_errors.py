"""benchmarks/unguided_errors.py: the error anatomy adds up and counts each error where it is;
the AUROC is the Mann–Whitney statistic."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.unguided_errors import auroc, error_anatomy
from online.regions import REGIONS


def test_auroc_ranks_and_ties_like_the_pairwise_definition():
    rng = np.random.default_rng(0)
    s = rng.integers(0, 5, 300).astype(float)  # many ties
    p = rng.random(300) < 0.3
    pos, neg = s[p], s[~p]
    brute = ((pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()) / (
        len(pos) * len(neg))
    assert auroc(s, p) == pytest.approx(brute)
    x = np.arange(10.0)
    assert auroc(x, x >= 5) == 1.0 and auroc(-x, x >= 5) == 0.0
    assert auroc(np.ones(10), x >= 5) == 0.5
    assert np.isnan(auroc(x, np.zeros(10, bool)))


def test_the_anatomy_puts_a_false_match_blob_and_an_edge_line_where_they_are():
    h, w = 60, 80
    gt = np.full((h, w), 5.0, np.float32)
    gt[:, :4] = 0  # unknown strip: not counted anywhere
    regions = {r: np.zeros((h, w), bool) for r in REGIONS}
    regions["textured"][:, 4:] = True
    regions["low_texture"][10:30, 10:30] = True  # where the blob is
    regions["textured"][10:30, 10:30] = False
    regions["edge"][:, 50] = True
    regions["textured"][:, 50] = False
    pred = gt.copy()
    pred[10:30, 10:30] += 4.0  # a 400-px over-estimate over a low-texture patch
    pred[:, 50] -= 3.0  # a one-px line of under-estimates at an edge
    pred[40, 60] += 2.5  # speckle
    pred[:, :4] = 99.0
    n = h * (w - 4)
    a = error_anatomy(pred, gt, regions, blob_px=200)
    assert a["bad"] == pytest.approx((400 + 60 + 1) / n * 100)
    assert a["over"] == pytest.approx(401 / n * 100) and a["under"] == pytest.approx(60 / n * 100)
    assert a["low_texture"] == pytest.approx(400 / n * 100)
    assert a["edge"] == pytest.approx(60 / n * 100)
    assert a["textured"] == pytest.approx(1 / n * 100) and a["occluded"] == 0
    assert a["blobs"] == pytest.approx(400 / n * 100)  # the 60-px line is not a blob at 200 px
    assert a["thin"] == pytest.approx(61 / n * 100)
    assert sum(a[r] for r in REGIONS) == pytest.approx(a["bad"])
    # at a 50-px threshold the line is a blob too
    assert error_anatomy(pred, gt, regions, blob_px=50)["blobs"] == pytest.approx(460 / n * 100)
