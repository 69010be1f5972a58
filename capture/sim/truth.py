"""Exact ground truth of the ideal rig: center-view disparity and per-view occlusion masks.

Both are computed by ray casting at pixel centres (not from the anti-aliased colour render): the
disparity of a center pixel is ``f·b/Z`` of the nearest plane its ray hits, and a center pixel is
occluded in a side view when the segment from that side camera to the pixel's 3-D point hits
another plane first, or the point projects outside the side image.
"""

from __future__ import annotations

import numpy as np

from capture.sim.cameras import SimCamera
from capture.sim.render import TexturedPlane, _hit, depth_pass, plane_to_pixel


def center_depth(center: SimCamera, planes: list[TexturedPlane]):
    """(invdepth (H, W) float64 1/m, ids (H, W) int16) of the center camera (see depth_pass)."""
    return depth_pass(center.K, center.R, center.t, center.width, center.height, planes)


def disparity_from_invdepth(invdepth: np.ndarray, focal_px: float, baseline_m: float) -> np.ndarray:
    """(H, W) float32 disparity ``f·b/Z`` in px; 0 where nothing was hit (unknown)."""
    return (focal_px * baseline_m * invdepth).astype(np.float32)


def occlusion_mask(center: SimCamera, side: SimCamera, planes: list[TexturedPlane],
                   invdepth: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """(H, W) bool: True where the center pixel's 3-D point is not visible in ``side``.

    invdepth, ids: the center camera's depth pass. Pixels with no hit count as occluded.
    """
    H, W = invdepth.shape
    us, vs = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    hit = invdepth > 0
    z = np.where(hit, 1.0 / np.where(hit, invdepth, 1.0), 1.0)
    rays = np.stack([us, vs, np.ones_like(us)], axis=-1) @ np.linalg.inv(center.K).T
    X_c = rays * z[..., None]
    X_w = (X_c - center.t) @ center.R  # R^T (X_c − t), row-vector form
    X_s = X_w @ side.R.T + side.t
    p = X_s @ side.K.T
    zs = p[..., 2]
    front = zs > 1e-9
    zs_safe = np.where(front, zs, 1.0)
    u2, v2 = p[..., 0] / zs_safe, p[..., 1] / zs_safe
    occ = ~hit | ~front
    occ |= (u2 < -0.5) | (u2 > side.width - 0.5) | (v2 < -0.5) | (v2 > side.height - 0.5)
    inv_point = 1.0 / zs_safe
    for j, plane in enumerate(planes):
        G = plane_to_pixel(side.K, side.R, side.t, plane)
        inv_j, inside_j = _hit(np.linalg.inv(G), plane, u2, v2, np.float64)
        # a plane cannot occlude itself; a relative margin absorbs rounding at equal depth
        occ |= inside_j & (ids != j) & (inv_j > inv_point * (1.0 + 1e-9))
    return occ
