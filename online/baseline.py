"""The no-network multiscopic baseline: the guided stage's hint with its holes filled, no
learning anywhere — the bar a learned stage must beat on every set (DESIGN.md, "Depth: what the
learned matcher must beat"; ``rigd eval --method proxy``).

    hint  = multiscopic_proxy(views, GUIDE_PROXY)     SGBM center→right and center→left, kept
                                                      where both agree or one pair's left–right
                                                      check passes (online/guide.py, proxy.py)
    fill  = background_fill(hint)                     per row, the smaller of the nearest kept
                                                      values to the left and the right
                                                      (online/refine.py, SGBM's own hole fill)
    rows with no kept pixel: the same fill down the column, then 0 where the image has none

With two views (no left view) the hint is the center→right SGBM map kept where its left–right
check passes, so the baseline is SGBM's left–right check alone plus the fill: what a user of a
two-camera rig gets from OpenCV (``--method sgbm`` differs only in SGBM's search range, which the
proxy caps at a quarter of the image width).

Images: (H, W, 3) uint8 RGB. Maps: (H, W) float32 px of the reference baseline.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from online.guide import GUIDE_PROXY
from online.proxy import multiscopic_proxy
from online.refine import row_fill


def fill_holes(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(H, W) float32: ``values`` where ``valid``, elsewhere the row's background fill (the
    smaller of the nearest valid values to the left and right); a row without any valid pixel
    takes the same fill along its column, and an image without any valid pixel is 0. Every
    pixel of the result is finite. values: (H, W) px; valid: (H, W) bool."""
    v = np.asarray(values, np.float32)
    ok = np.asarray(valid, bool)
    if v.shape != ok.shape or v.ndim != 2:
        raise ValueError(f"expected values and valid of one (H, W) shape, got {v.shape} and "
                         f"{ok.shape}")
    t = torch.from_numpy(np.ascontiguousarray(v))[None, None]
    m = torch.from_numpy(np.ascontiguousarray(ok))[None, None]
    # the guided stage's hole fill (its hole_fill switch) is this same function
    return row_fill(t, m)[0, 0].numpy().astype(np.float32)


def proxy_baseline(images: dict[str, np.ndarray], scales: dict[str, float],
                   max_disp: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """(disparity (H, W) float32 reference px at every pixel, hint keep mask (H, W) bool): the
    guide-configuration proxy of ``images`` (view → (H, W, 3) uint8; center and at least one of
    left/right; ``scales`` view → s_k) with its holes filled by :func:`fill_holes`. Costs two
    SGBM runs (one with a single side view)."""
    proxy, keep = multiscopic_proxy(images, scales, replace(GUIDE_PROXY, max_disp=max_disp))
    return fill_holes(proxy, keep), keep
