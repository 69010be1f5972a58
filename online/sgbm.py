"""The classical peer: OpenCV StereoSGBM with the center view as reference.

OpenCV's matcher takes the *left* image of a pair as reference and finds d with
left(x) = right(x − d): that is our center–right pair with center as "left".
"""

from __future__ import annotations

import cv2
import numpy as np

from rig.errors import DataError


def search_range(max_disp: int) -> int:
    """StereoSGBM's ``numDisparities`` for ``max_disp``: rounded up to a multiple of 16, ≥ 16."""
    return max(16, int(np.ceil(max_disp / 16.0)) * 16)


def check_width(width: int, max_disp: int, what: str = "images", advice: str = "") -> None:
    """Refuse images too narrow for the search range: OpenCV's SGBM needs more columns than
    ``numDisparities`` (measured with OpenCV 5.1: at width = range − 1 it crashes the process
    with a segmentation fault, at other narrow widths it raises a cv2.error with an absurd
    allocation size), so the check must come before the call, never after."""
    n = search_range(max_disp)
    if width <= n:
        raise DataError(f"{what}: expected images wider than StereoSGBM's search range of {n} px "
                        f"(at least {n + 1} px), got {width} px; {advice or 'use larger images'}")


def fill_invalid(disp: np.ndarray) -> np.ndarray:
    """Replace invalid (≤ 0 or non-finite) pixels by the smaller of the nearest valid values to
    their left and right along the row (a background fill, as the KITTI devkit does for sparse
    methods), 0 where a row has no valid pixel."""
    d = disp.astype(np.float32).copy()
    bad = ~np.isfinite(d) | (d <= 0)
    if not bad.any():
        return d
    h, w = d.shape
    idx = np.where(~bad, np.arange(w)[None, :], 0)
    np.maximum.accumulate(idx, axis=1, out=idx)
    left = d[np.arange(h)[:, None], idx]
    left[(idx == 0) & bad[:, :1]] = np.inf
    ridx = np.where(~bad, np.arange(w)[None, :], w - 1)
    ridx = np.minimum.accumulate(ridx[:, ::-1], axis=1)[:, ::-1]
    right = d[np.arange(h)[:, None], ridx]
    right[(ridx == w - 1) & bad[:, -1:]] = np.inf
    fill = np.minimum(left, right)
    fill[~np.isfinite(fill)] = 0.0
    d[bad] = fill[bad]
    return d


# StereoSGBM's speckle filter here: a connected region (neighbours within SPECKLE_RANGE_PX of
# each other) of fewer than SPECKLE_WINDOW pixels is invalid. The net's left–right checked
# output gets the same filter (online/consistency.py), so both meet on one post-processing.
SPECKLE_WINDOW = 100
SPECKLE_RANGE_PX = 2


def sgbm_disparity(center_rgb: np.ndarray, right_rgb: np.ndarray, max_disp: int,
                   block: int = 5, fill: bool = True) -> np.ndarray:
    """(H, W) float32 disparity px of the center view (I_c(u) ≈ I_r(u − D)), from (H, W, 3)
    uint8 RGB images. max_disp is rounded up to a multiple of 16; invalid pixels are
    background-filled (``fill``) or 0. DataError for images no wider than that range."""
    if center_rgb.shape != right_rgb.shape or center_rgb.ndim != 3:
        raise ValueError(f"expected two (H, W, 3) images of one shape, got {center_rgb.shape} "
                         f"and {right_rgb.shape}")
    n = search_range(max_disp)
    h, w = center_rgb.shape[:2]
    check_width(w, n, f"images of {w}×{h} px")
    # P1/P2: OpenCV's documented recommendation 8·cn·block² and 32·cn·block²
    matcher = cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=n, blockSize=block,
        P1=8 * 3 * block * block, P2=32 * 3 * block * block,
        disp12MaxDiff=1, uniquenessRatio=10, speckleWindowSize=SPECKLE_WINDOW,
        speckleRange=SPECKLE_RANGE_PX,
        preFilterCap=63, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    raw = matcher.compute(cv2.cvtColor(center_rgb, cv2.COLOR_RGB2BGR),
                          cv2.cvtColor(right_rgb, cv2.COLOR_RGB2BGR))
    disp = raw.astype(np.float32) / 16.0  # fixed point, 4 fractional bits
    disp[raw < 0] = 0.0
    return fill_invalid(disp) if fill else disp
