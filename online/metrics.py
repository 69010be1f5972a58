"""Disparity error metrics (the paper's synthetic-set and KITTI metrics).

EPE: mean |pred − gt| px. Bad-t: % of pixels with error > t px (t = 0.5, 1, 2).
D1: % of pixels with error > 3 px AND > 5 % of the true disparity (KITTI 2015 D1-all).
Where an occlusion mask is given, the same metrics over occluded pixels get an ``_occ`` suffix.
"""

from __future__ import annotations

import numpy as np

METRIC_NAMES = ("epe", "bad0.5", "bad1", "bad2", "d1")


def _as_array(name: str, x) -> np.ndarray:
    a = x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)
    a = np.squeeze(a)
    if a.ndim != 2:
        raise ValueError(f"{name}: expected (H, W), got {a.shape}")
    return a


def _metrics(err: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    if err.size == 0:
        return {k: float("nan") for k in METRIC_NAMES}
    return {
        "epe": float(err.mean()),
        "bad0.5": float((err > 0.5).mean() * 100),
        "bad1": float((err > 1.0).mean() * 100),
        "bad2": float((err > 2.0).mean() * 100),
        "d1": float(((err > 3.0) & (err > 0.05 * np.abs(gt))).mean() * 100),
    }


def disparity_metrics(pred, gt, valid=None, occluded=None) -> dict[str, float]:
    """pred, gt: (H, W) px; valid: (H, W) bool of pixels with ground truth (default: gt > 0 and
    finite); occluded: (H, W) bool. Returns epe, bad0.5, bad1, bad2, d1 (in %), ``n`` (pixels),
    and with ``occluded`` the same with ``_occ`` (and ``n_occ``)."""
    p, g = _as_array("pred", pred).astype(np.float64), _as_array("gt", gt).astype(np.float64)
    if p.shape != g.shape:
        raise ValueError(f"pred: expected the gt shape {g.shape}, got {p.shape}")
    v = np.isfinite(g) & (g > 0) if valid is None else _as_array("valid", valid).astype(bool)
    if v.shape != g.shape:
        raise ValueError(f"valid: expected {g.shape}, got {v.shape}")
    v = v & np.isfinite(g)
    err = np.abs(np.nan_to_num(p, nan=0.0) - g)
    out = _metrics(err[v], g[v])
    out["n"] = int(v.sum())
    if occluded is not None:
        o = _as_array("occluded", occluded).astype(bool)
        if o.shape != g.shape:
            raise ValueError(f"occluded: expected {g.shape}, got {o.shape}")
        m = v & o
        out.update({f"{k}_occ": val for k, val in _metrics(err[m], g[m]).items()})
        out["n_occ"] = int(m.sum())
    return out


def mean_metrics(rows: list[dict[str, float]]) -> dict[str, float]:
    """Per-scene mean of each metric (NaN rows of a metric skipped), as KITTI averages images."""
    keys = [k for k in rows[0] if not k.startswith("n")] if rows else []
    out = {}
    for k in keys:
        vals = [r[k] for r in rows if k in r and np.isfinite(r[k])]
        out[k] = float(np.mean(vals)) if vals else float("nan")
    out["scenes"] = len(rows)
    return out
