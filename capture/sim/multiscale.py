"""One sim scene at several image sizes: area-downscaled copies with exact ground truth.

A camera of 1/k the resolution, same field of view, sees what the box filter (cv2.INTER_AREA,
exact for an integer k) makes of the full-size image, and its pixel (u, v) is the full-size
camera's point ``(k·u + (k − 1)/2, k·v + (k − 1)/2)`` (render.supersample_matrix). So the
downscaled copy's disparity is ray cast again with ``K_k = S_k⁻¹·K`` at the pixel centres of
the small image — exact, not an average of the full-size map across depth edges — and its
values are the full-size ones divided by k.

Why: a net trained at one image size learns that size's disparity range and pixel-level
texture; cameras are used from 160 to 1920 px wide, and area-downscaled images (sharp, little
noise, aliasing-free) fooled the net trained at 640 px.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from capture.sim.render import depth_pass, supersample_matrix
from capture.sim.rig import SimRig
from capture.sim.truth import disparity_from_invdepth


@dataclass
class ScaledScene:
    """images: view → (H, W, 3) uint8 RGB; gt: (H, W) float32 center-view disparity in px of
    this size (0 = no surface); factor: the downscale factor from the rendered size."""

    images: dict[str, np.ndarray]
    gt: np.ndarray
    factor: int


def render_scales(rig: SimRig, factors: Sequence[int] = (1,), t: float = 0.0) -> list[ScaledScene]:
    """The rig's ideal render at scene time ``t`` and its copies downscaled by each factor
    (integers ≥ 1 that divide the rendered width and height), in the order given."""
    cfg = rig.cfg
    for k in factors:
        if k < 1 or cfg.width % k or cfg.height % k:
            raise ValueError(f"render_scales: expected factors ≥ 1 dividing {cfg.width}×"
                             f"{cfg.height}, got {k}")
    mv = rig.render(t=t, output="ideal", occlusion=False)
    planes = rig.layout.planes_at(t)
    center = rig.ideal_cameras["center"]
    out = []
    for k in factors:
        if k == 1:
            out.append(ScaledScene(dict(mv.images), mv.gt_disparity.astype(np.float32), 1))
            continue
        w, h = cfg.width // k, cfg.height // k
        images = {v: cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
                  for v, img in mv.images.items()}
        K = np.linalg.inv(supersample_matrix(k)) @ center.K
        invd, _ = depth_pass(K, center.R, center.t, w, h, planes)
        out.append(ScaledScene(images, disparity_from_invdepth(invd, cfg.focal_px / k,
                                                               cfg.baseline_m), k))
    return out
