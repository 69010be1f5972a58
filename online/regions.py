"""Region types of the center view, to report a matcher where it succeeds and where it fails.

Every pixel with ground truth falls in exactly one region, checked in this order:

- ``occluded``: hidden in at least one side view (the occlusion masks of the scene);
- ``edge``: within ``edge_radius`` px of a depth discontinuity (|∂D| > ``edge_jump`` px in
  the ground truth);
- ``low_texture``: local grey-level standard deviation in a ``window``×``window`` box below
  ``texture_std`` (0–255 scale): textureless walls, smooth gradients, faint noise;
- ``textured``: the rest — where any matcher should do well.

Images (H, W, 3) uint8 RGB; disparity (H, W) px (0 or non-finite = unknown); masks (H, W) bool.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from online.metrics import disparity_metrics

REGIONS = ("textured", "low_texture", "edge", "occluded")


@dataclass(frozen=True)
class RegionConfig:
    """window: box (px) of the texture measure; texture_std: grey-level std below which a
    pixel is low-texture; edge_jump: GT disparity step (px) that is a depth edge;
    edge_radius: px around an edge that count as "edge"."""

    window: int = 9
    texture_std: float = 4.0
    edge_jump: float = 1.0
    edge_radius: int = 2


def local_std(gray: np.ndarray, window: int) -> np.ndarray:
    """(H, W) float32 standard deviation of ``gray`` in a ``window``² box (reflect borders)."""
    g = gray.astype(np.float32)
    m = cv2.boxFilter(g, -1, (window, window), borderType=cv2.BORDER_REFLECT)
    m2 = cv2.boxFilter(g * g, -1, (window, window), borderType=cv2.BORDER_REFLECT)
    return np.sqrt(np.maximum(m2 - m * m, 0.0))


def depth_edges(gt: np.ndarray, jump: float, radius: int) -> np.ndarray:
    """(H, W) bool: within ``radius`` px of a GT step larger than ``jump`` px (unknown pixels
    next to known ones do not count as edges)."""
    d = np.nan_to_num(gt.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    known = d > 0
    e = np.zeros(d.shape, bool)
    dx = (np.abs(np.diff(d, axis=1)) > jump) & known[:, 1:] & known[:, :-1]
    dy = (np.abs(np.diff(d, axis=0)) > jump) & known[1:, :] & known[:-1, :]
    e[:, 1:] |= dx
    e[:, :-1] |= dx
    e[1:, :] |= dy
    e[:-1, :] |= dy
    if radius > 0:
        k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
        e = cv2.dilate(e.astype(np.uint8), k) > 0
    return e


def region_masks(center: np.ndarray, gt: np.ndarray, occluded: np.ndarray | None = None,
                 cfg: RegionConfig = RegionConfig()) -> dict[str, np.ndarray]:
    """region → (H, W) bool, disjoint, covering every pixel with ground truth (module
    docstring). ``occluded``: union of the side views' occlusion masks, None = unknown."""
    if center.ndim != 3 or center.shape[:2] != gt.shape:
        raise ValueError(f"center: expected (H, W, 3) of the gt's {gt.shape}, got {center.shape}")
    known = np.isfinite(gt) & (gt > 0)
    occ = (np.asarray(occluded, bool) if occluded is not None else np.zeros(gt.shape, bool)) & known
    edge = depth_edges(gt, cfg.edge_jump, cfg.edge_radius) & known & ~occ
    gray = cv2.cvtColor(center, cv2.COLOR_RGB2GRAY)
    low = (local_std(gray, cfg.window) < cfg.texture_std) & known & ~occ & ~edge
    textured = known & ~occ & ~edge & ~low
    return {"textured": textured, "low_texture": low, "edge": edge, "occluded": occ}


def metrics_by_region(pred: np.ndarray, gt: np.ndarray,
                      masks: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """region → disparity_metrics over that region's pixels (NaN metrics where it is empty),
    plus "all" over every pixel with ground truth."""
    out = {"all": disparity_metrics(pred, gt)}
    for name, m in masks.items():
        out[name] = disparity_metrics(pred, gt, valid=m)
    return out
