"""Where the unguided network's errors are on the held-out sets, and whether its own σ or a
second scale could find them without labels.

Issue 22 asks the unguided default weights for Bad-2 at or below SGBM's; on the Middlebury
triplets they are at 2.14 % against 1.55 %. This takes each held-out scene
(benchmarks/heldout_eval.py) and splits the unguided net's Bad-2 (% of the pixels with ground
truth; the parts add up to it) three ways:

- **sign**: over-estimates (D > D* + 2) against under-estimates;
- **region** (online/regions.py): textured, low texture, depth edge, occluded;
- **shape**: in *blobs* (8-connected bad regions of at least ``--blob-px`` pixels: a false
  match over an area) against thin or scattered errors (edges, speckle).

Then two label-free checks of whether the errors can be found from the net's output alone:

- ``σ AUROC``: the probability that a bad pixel has a larger log σ than a good one (0.5: σ
  says nothing; 1: it ranks every bad pixel above every good one);
- ``σ fill``: the pixels above the scene's 90th log-σ percentile replaced by the row
  background fill of the rest (online/baseline.py ``fill_holes``);
- ``half fuse``: the net also run at half size; where the two maps differ by more than 2 px
  the half-size one is taken (its receptive field covers twice the area).

    RIGD_EVAL_DATA=... python -m benchmarks.unguided_errors [--checkpoint C] [--threads 2]

Prints the table, writes benchmarks/results/unguided_errors.json.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from benchmarks.common import report
from benchmarks.depth_results import _occluded, _view_tensors
from benchmarks.heldout_eval import fill_holes, require_sets, sgbm_predict, trainer_from
from online.checkpoint import DEFAULT_WEIGHTS
from online.metrics import disparity_metrics
from online.regions import REGIONS, region_masks


def auroc(score: np.ndarray, positive: np.ndarray) -> float:
    """P(score of a positive > score of a negative), ties counting half (the Mann–Whitney U
    statistic over n⁺·n⁻); NaN when either class is empty. score, positive: same shape."""
    s = np.asarray(score, np.float64).ravel()
    p = np.asarray(positive, bool).ravel()
    n_pos, n_neg = int(p.sum()), int((~p).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(s, kind="mergesort")
    ranks = np.empty(len(s), np.float64)
    ranks[order] = np.arange(1, len(s) + 1)
    # average ranks of ties
    _, inverse, counts = np.unique(s, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse, weights=ranks)
    ranks = (sums / counts)[inverse]
    u = ranks[p].sum() - n_pos * (n_pos + 1) / 2
    return float(u / (n_pos * n_neg))


def error_anatomy(pred: np.ndarray, gt: np.ndarray, regions: dict[str, np.ndarray],
                  blob_px: int = 200, thr: float = 2.0) -> dict[str, float]:
    """The Bad-``thr`` of ``pred`` (% of pixels with ground truth, gt > 0) split by sign, by
    region and by shape (module docstring); each split adds up to ``bad``. pred, gt: (H, W) px;
    regions: disjoint (H, W) bool masks covering the known pixels (online/regions.py)."""
    known = np.isfinite(gt) & (gt > 0)
    n = max(1, int(known.sum()))
    err = np.nan_to_num(pred, nan=1e9) - gt
    bad = known & (np.abs(err) > thr)
    out = {"bad": bad.sum() / n * 100, "over": (bad & (err > 0)).sum() / n * 100,
           "under": (bad & (err < 0)).sum() / n * 100}
    for r in REGIONS:
        out[r] = (bad & regions[r]).sum() / n * 100
    count, labels, stats, _ = cv2.connectedComponentsWithStats(bad.astype(np.uint8), connectivity=8)
    big = np.zeros(count, bool)
    big[1:] = stats[1:, cv2.CC_STAT_AREA] >= blob_px
    out["blobs"] = (bad & big[labels]).sum() / n * 100
    out["thin"] = out["bad"] - out["blobs"]
    return {k: float(v) for k, v in out.items()}


def _bad2(pred: np.ndarray, gt: np.ndarray) -> float:
    return disparity_metrics(pred, gt)["bad2"]


def _predict(tr, images: dict[str, torch.Tensor], f: float) -> tuple[np.ndarray, np.ndarray]:
    """(disparity px of the pair, log σ), (H, W) each, the net run at ``f`` × the size and
    brought back (disparities ÷ f)."""
    if f == 1.0:
        d, s = tr.predict(images)["right"]
    else:
        small = {v: F.interpolate(t, scale_factor=f, mode="area") for v, t in images.items()}
        d, s = tr.predict(small)["right"]
        size = images["center"].shape[-2:]
        d = F.interpolate(d, size=size, mode="bilinear", align_corners=False) / f
        s = F.interpolate(s, size=size, mode="bilinear", align_corners=False)
    return d[0, 0].numpy(), s[0, 0].numpy()


def scene_row(tr, mv, blob_px: int) -> dict[str, float]:
    """Every figure of the module docstring for one scene (center→right, reference px)."""
    gt = np.nan_to_num(mv.gt_disparity.astype(np.float32), nan=0.0)
    scale = float(mv.scale("right"))
    images = _view_tensors(mv, ("center", "right"))
    d, log_sigma = _predict(tr, images, 1.0)
    half, _ = _predict(tr, images, 0.5)
    d, half = d / scale, half / scale
    known = gt > 0
    regions = region_masks(mv.images["center"], gt, _occluded(mv))
    row = {f"net {k}": v for k, v in error_anatomy(d, gt, regions, blob_px).items()}
    row["sgbm"] = _bad2(sgbm_predict(mv), gt)
    bad = known & (np.abs(d - gt) > 2.0)
    row["σ AUROC"] = auroc(log_sigma[known], bad[known])
    row["σ fill"] = _bad2(fill_holes(d, log_sigma < np.percentile(log_sigma, 90)), gt)
    row["half fuse"] = _bad2(np.where(np.abs(d - half) <= 2.0, d, half), gt)
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=str(DEFAULT_WEIGHTS))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--blob-px", type=int, default=200,
                    help="smallest 8-connected bad region counted as a blob (px)")
    ap.add_argument("--quick", action="store_true", help="two scenes per set")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    sets = require_sets("unguided_errors", args.quick)
    tr = trainer_from(Path(args.checkpoint), 0.0, 1e-4)  # inference only
    cols = ["sgbm", "net bad", "net over", "net under", *(f"net {r}" for r in REGIONS),
            "net blobs", "net thin", "σ AUROC", "σ fill", "half fuse"]
    rows, per_scene = [], {}
    for name, scenes in sets:
        got = [scene_row(tr, mv, args.blob_px) for mv in scenes]
        per_scene[name] = [{"scene": str(mv.extra.get("scene", "?")), **g}
                           for mv, g in zip(scenes, got, strict=True)]
        rows.append([name, len(scenes), *(float(np.nanmean([g[c] for g in got])) for c in cols)])
        print(f"[unguided_errors] {name}: done", flush=True)
    report("unguided_errors", ["set", "scenes", *cols], rows,
           {"checkpoint": args.checkpoint, "blob_px": args.blob_px, "per_scene": per_scene})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
