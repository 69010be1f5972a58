"""Exact ground truth of the ideal rig: center-view disparity and per-view occlusion masks.

Both are computed by ray casting at pixel centres (not from the anti-aliased colour render): the
disparity of a center pixel is ``f·b/Z`` of the nearest plane its ray hits, and a center pixel is
occluded in a side view when the segment from that side camera to the pixel's 3-D point hits
another plane first, or the point projects outside the side image.
"""

from __future__ import annotations

import numpy as np

from capture.sim.cameras import SimCamera
from capture.sim.render import TexturedPlane, _bbox, _hit, depth_pass, plane_to_pixel


def center_depth(center: SimCamera, planes: list[TexturedPlane]):
    """(invdepth (H, W) float64 1/m, ids (H, W) int16) of the center camera (see depth_pass)."""
    return depth_pass(center.K, center.R, center.t, center.width, center.height, planes)


def disparity_from_invdepth(invdepth: np.ndarray, focal_px: float, baseline_m: float) -> np.ndarray:
    """(H, W) float32 disparity ``f·b/Z`` in px; 0 where nothing was hit (unknown)."""
    return (focal_px * baseline_m * invdepth).astype(np.float32)


def occlusion_mask(center: SimCamera, side: SimCamera, planes: list[TexturedPlane],
                   invdepth: np.ndarray, ids: np.ndarray, backdrop: bool = False) -> np.ndarray:
    """(H, W) bool: True where the center pixel's 3-D point is not visible in ``side``.

    invdepth, ids: the center camera's depth pass. Pixels with no hit count as occluded.
    backdrop: planes[0] is behind every other plane, so it cannot occlude anything.
    """
    H, W = invdepth.shape
    us = np.arange(W, dtype=np.float64)[None, :]
    vs = np.arange(H, dtype=np.float64)[:, None]
    hit = invdepth > 0
    # Center pixel (u, v) at inverse depth q is X_c = K_c⁻¹[u, v, 1]/q; in the side camera,
    # p = K_s(R_s R_cᵀ(X_c − t_c) + t_s) = (M·[u, v, 1] + m·q)/q with M = K_s R_s R_cᵀ K_c⁻¹ and
    # m = K_s(t_s − R_s R_cᵀ t_c): the side pixel is affine terms plus q times a constant, and
    # the side camera's inverse depth of the point is q/(row 2 of M·[u, v, 1] + m₂·q).
    Rsc = side.R @ center.R.T
    M = side.K @ Rsc @ np.linalg.inv(center.K)
    m = side.K @ (side.t - Rsc @ center.t)
    q = invdepth
    num = [(M[k, 0] * us + M[k, 2]) + M[k, 1] * vs + m[k] * q for k in range(3)]
    zs = num[2]  # = z_side · q
    front = zs > 1e-12
    zs_safe = np.where(front, zs, 1.0)
    u2, v2 = num[0] / zs_safe, num[1] / zs_safe
    occ = ~hit | ~front
    occ |= (u2 < -0.5) | (u2 > side.width - 0.5) | (v2 < -0.5) | (v2 > side.height - 0.5)
    inv_point = q / zs_safe
    # Per row / column ranges of the side-view coordinates: a center pixel can only be hidden
    # by plane j if its row and its column reach into j's side-view bounding box, which bounds
    # a window of center pixels to test (for an ideal rig: j's box widened by the disparity).
    row_lo, row_hi = v2.min(axis=1), v2.max(axis=1)
    col_lo, col_hi = u2.min(axis=0), u2.max(axis=0)
    for j, plane in enumerate(planes):
        if backdrop and j == 0:
            continue
        G = plane_to_pixel(side.K, side.R, side.t, plane)
        box = _bbox(G, plane, side.width, side.height)
        if box is None:
            continue
        bx0, by0, bx1, by1 = box
        rows = np.nonzero((row_hi >= by0 - 1) & (row_lo <= by1))[0]
        cols = np.nonzero((col_hi >= bx0 - 1) & (col_lo <= bx1))[0]
        if rows.size == 0 or cols.size == 0:
            continue
        win = np.s_[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
        inv_j, inside_j = _hit(np.linalg.inv(G), plane, u2[win], v2[win], np.float64)
        # a plane cannot occlude itself; a relative margin absorbs rounding at equal depth
        occ[win] |= inside_j & (ids[win] != j) & (inv_j > inv_point[win] * (1.0 + 1e-9))
    return occ
