"""Multiscopic proxy labels: StereoSGBM disparities that a three-camera rig can cross-check.

Beyond the paper (Tonioni et al. ICCV 2017, Aleotti et al. ECCV 2020: distil a classical
matcher's confident pixels). A pair gives one SGBM map and its own left–right check; a rig
with a view on each side of the center gives two independent maps of the SAME center view:

    D_r  = SGBM(center → right)                                    (px of the right baseline)
    D_l  = mirror(SGBM(mirror(center) → mirror(left)))             (px of the left baseline)
    both  = LR-valid(D_r) ∧ LR-valid(D_l) ∧ |D_r / s_r − D_l / s_l| ≤ tol      (reference px)
    one   = LR-valid(D_r) xor LR-valid(D_l)                      (``one_sided``, the default)
    proxy = (D_r / s_r + D_l / s_l) / 2 on ``both``, the valid side's value on ``one``, 0 else

A pixel that passes one pair's left–right check and fails the other's is, in the common case,
occluded in the failing side view (a background strip beside a foreground edge is hidden in
the right view on one side of the object and in the left view on the other) — or lies in the
strip that side's SGBM never searches (its first ``max_disp`` columns). The valid side's value
is then the label a two-camera rig never gets: measured on 8 ideal-sim scenes (seed 4242)
these pixels are 23 % of the image at EPE 0.24 px, and cover 74 % of the occluded pixels,
where the net trained on the cross-checked pixels alone was off by > 2 px on 62 %.

A wrong SGBM match (a repeated pattern, a textureless patch, an occlusion on one side) rarely
lands on the same wrong disparity from the other side, so the agreement mask keeps what both
agree on, with a fraction of the error of either. The network then learns from those pixels
(:func:`proxy_loss`) and fills the rest from the photometric, mutual and smoothness terms.

Images: (H, W, 3) uint8 RGB. Maps: (H, W) float32 px of the reference baseline; masks bool.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
import torch
from torch import Tensor

from online.refine import background_fill
from online.regions import local_std
from online.sgbm import sgbm_disparity


@dataclass(frozen=True)
class ProxyConfig:
    """max_disp: SGBM's search range in px of the widest pair (rounded up to 16).
    tolerance_px: largest |D_r/s_r − D_l/s_l| kept, in reference px. block: SGBM window.
    min_texture_std: grey-level std (9×9 box, 0–255) below which a pixel is dropped: where
    there is no texture both pairs can agree on the same wrong fill. erode: px of erosion of
    the kept mask (isolated pixels and the rims of SGBM's speckle-filtered blobs go).
    one_sided: also keep the pixels where exactly one pair passes its left–right check (that
    pair's value; see the module docstring); False = the cross-checked pixels only.
    Measured on 4 hard-sim scenes (seed 4243): Bad-1 of the kept pixels 15.7 % → 8.2 %,
    density 43 → 35 %; ideal sim 0.37 → 0.11 %; Middlebury 0.78 → 0.69 % at density 69 → 52 %.
    """

    max_disp: int = 64
    tolerance_px: float = 1.0
    block: int = 5
    min_texture_std: float = 3.0
    erode: int = 1
    one_sided: bool = True


def sgbm_left(center: np.ndarray, left: np.ndarray, max_disp: int, block: int = 5) -> np.ndarray:
    """SGBM disparity of the center view against the view to its LEFT (I_c(u) ≈ I_l(u + D)),
    by mirroring both images (the left view becomes a right view) and mirroring back.
    Invalid pixels (failed SGBM's left–right check) are 0."""
    d = sgbm_disparity(center[:, ::-1].copy(), left[:, ::-1].copy(), max_disp, block, fill=False)
    return d[:, ::-1].copy()


def multiscopic_proxy(images: dict[str, np.ndarray], scales: dict[str, float],
                      cfg: ProxyConfig = ProxyConfig()) -> tuple[np.ndarray, np.ndarray]:
    """(proxy (H, W) float32 reference px, keep (H, W) bool) of the center view; see the
    module docstring. The search range is capped at a quarter of the width (a multiple of 16,
    at least 16) so that both pairs see the middle of a narrow image. With only one of left/right the proxy is that pair's LR-checked SGBM map
    (no cross-check is possible). images: view → (H, W, 3) uint8; scales: view → s_k."""
    if "center" not in images:
        raise ValueError(f"images: expected a 'center' view, got {sorted(images)}")
    center = images["center"]
    # SGBM leaves its first numDisparities columns blank (and the mirrored pair its last):
    # on a narrow image a wide range would leave no column that both pairs see
    w = center.shape[1]
    cfg = replace(cfg, max_disp=max(16, min(cfg.max_disp, (w // 4) // 16 * 16)))
    maps = []
    if "right" in images:
        s = float(scales.get("right", 1.0))
        d = sgbm_disparity(center, images["right"], cfg.max_disp, cfg.block, fill=False)
        maps.append((d / s, d > 0))
    if "left" in images:
        s = float(scales.get("left", 1.0))
        d = sgbm_left(center, images["left"], cfg.max_disp, cfg.block)
        maps.append((d / s, d > 0))
    if not maps:
        raise ValueError(f"images: expected a 'left' or 'right' view, got {sorted(images)}")
    if len(maps) == 1:
        d, ok = maps[0]
        ok = _reliable(ok, center, cfg)
        return np.where(ok, d, 0.0).astype(np.float32), ok
    (dr, okr), (dl, okl) = maps
    both = okr & okl & (np.abs(dr - dl) <= cfg.tolerance_px)
    keep = _reliable((both | (okr ^ okl)) if cfg.one_sided else both, center, cfg)
    value = np.where(both, 0.5 * (dr + dl), np.where(okr, dr, dl))
    proxy = np.where(keep, value, 0.0).astype(np.float32)
    return proxy, keep


def _reliable(keep: np.ndarray, center: np.ndarray, cfg: ProxyConfig) -> np.ndarray:
    """``keep`` without textureless pixels and eroded by ``cfg.erode`` px (ProxyConfig)."""
    if cfg.min_texture_std > 0:
        gray = cv2.cvtColor(center, cv2.COLOR_RGB2GRAY)
        keep = keep & (local_std(gray, 9) >= cfg.min_texture_std)
    if cfg.erode > 0:
        k = np.ones((2 * cfg.erode + 1, 2 * cfg.erode + 1), np.uint8)
        keep = cv2.erode(keep.astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT,
                         borderValue=0) > 0
    return keep


def multiview_proxy(mv, cfg: ProxyConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`multiscopic_proxy` of a ``capture.multiview.Multiview``'s left/center/right views
    with their baseline scales."""
    views = [v for v in ("left", "center", "right") if v in mv.images]
    return multiscopic_proxy({v: mv.images[v] for v in views},
                             {v: float(mv.scale(v)) for v in views if v != "center"},
                             cfg or ProxyConfig())


def proxy_stats(proxy: np.ndarray, keep: np.ndarray, gt: np.ndarray | None) -> dict[str, float]:
    """Density (fraction of pixels kept) and, against ground truth where it is known (> 0),
    the proxy's EPE and Bad-1 (% of kept pixels off by > 1 px)."""
    out = {"density": float(keep.mean())}
    if gt is not None:
        m = keep & (gt > 0)
        if m.any():
            err = np.abs(proxy[m] - gt[m])
            out["epe"] = float(err.mean())
            out["bad1"] = float((err > 1.0).mean() * 100.0)
    return out


def hole_runs(keep: Tensor) -> Tensor:
    """(B, 1, H, W) int64: at each pixel that is not kept, the length (px) of the run of
    not-kept pixels along its row that it belongs to; 0 at kept pixels. keep: (B, 1, H, W)
    bool. A run open to the border counts to the border."""
    w = keep.shape[-1]
    cols = torch.arange(w, device=keep.device).expand_as(keep)
    last = torch.where(keep, cols, torch.full_like(cols, -1)).cummax(-1).values
    flipped = torch.where(keep.flip(-1), cols, torch.full_like(cols, -1)).cummax(-1).values
    nxt = (w - 1 - flipped).flip(-1)  # the first kept column at or after u (w: none)
    return torch.where(keep, torch.zeros_like(cols), nxt - last - 1)


def proxy_fill_target(proxy: Tensor, keep: Tensor, max_run: int = 32) -> tuple[Tensor, Tensor]:
    """(target, holes) of :func:`proxy_fill_loss`, both (B, 1, H, W): the row's background
    fill of the kept labels (online/refine.py ``background_fill``) and the interior holes of at
    most ``max_run`` px along the row where it applies. One per batch: the same for every side
    view's map. proxy: (B, 1, H, W) reference px; keep: (B, 1, H, W) bool. No gradient."""
    if proxy.shape != keep.shape:
        raise ValueError(f"proxy fill: expected proxy and keep of one shape, got "
                         f"{tuple(proxy.shape)}, {tuple(keep.shape)}")
    fill = background_fill(proxy.float(), keep, both_sides=True)
    holes = ~keep & torch.isfinite(fill) & (hole_runs(keep) <= max_run)
    return torch.where(holes, fill, torch.zeros_like(fill)), holes


def proxy_fill_loss(disp: Tensor, proxy: Tensor, keep: Tensor, eps: float = 0.1,
                    max_run: int = 32) -> Tensor:
    """The robust L1 of :func:`proxy_loss` in the proxy's *holes*, to the row's background
    fill of the kept labels (online/refine.py ``background_fill``: the smaller of the nearest
    kept values to the left and right). Holes open to the crop's border on their row have no
    such pair of neighbours and are left out, and so are runs of holes longer than
    ``max_run`` px along the row (:func:`hole_runs`). disp, proxy: (B, 1, H, W) reference px;
    keep: (B, 1, H, W) bool. 0 (with a gradient path) when there is no such hole pixel.
    (:func:`proxy_fill_target` then :func:`proxy_loss`.)

    Why ``max_run``: on the sim's exact disparity (four 640×480 scenes each; the shipped
    weights), in holes of ≤ 32 px the fill is nearer the truth than the net (ideal sim EPE 2.52
    vs 3.62 px, Bad-2 16 vs 37 %; hard sim 3.39 vs 3.98 px, 21 vs 34 %), but over all holes of
    the hard sim — wide textureless areas, 21 % of its pixels — it is worse (5.23 vs 3.06 px).

    Why: the unguided net's held-out errors are mostly confident over-estimates over areas
    where the proxy has no label — textureless planes and background hidden in a side view
    (benchmarks/unguided_errors.py) — which the photometric terms cannot settle (flat there)
    and the proxy term never sees. The background fill is what the no-network baseline puts
    there, and it scores 0.93 % Bad-2 on the held-out triplets where the net scores 2.14."""
    if disp.shape != proxy.shape:
        raise ValueError(f"proxy fill: expected disp and proxy of one shape, got "
                         f"{tuple(disp.shape)}, {tuple(proxy.shape)}")
    target, holes = proxy_fill_target(proxy, keep, max_run)
    return proxy_loss(disp, target.to(disp.dtype), holes, eps)


def proxy_loss(disp: Tensor, proxy: Tensor, keep: Tensor, eps: float = 0.1) -> Tensor:
    """Robust (Charbonnier) L1 on the kept pixels: mean over kept pixels of
    √((D − P)² + ε²) − ε. disp, proxy: (B, 1, H, W) reference px; keep: (B, 1, H, W) bool.
    0 (with a gradient path) when no pixel is kept."""
    if disp.shape != proxy.shape or disp.shape != keep.shape:
        raise ValueError(f"proxy: expected disp, proxy and keep of one shape, got "
                         f"{tuple(disp.shape)}, {tuple(proxy.shape)}, {tuple(keep.shape)}")
    m = keep.to(disp.dtype)
    r = torch.sqrt((disp - proxy) ** 2 + eps * eps) - eps
    return (r * m).sum() / m.sum().clamp_min(1.0)
