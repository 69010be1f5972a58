"""The hint of the guided stage (online/refine.py ``GuideStage``): the multiscopic SGBM proxy
as a disparity hint for each pair, and the training dropout that makes holes in it.

The proxy is one map of the center view in reference px (online/proxy.py); pair ``v`` reads it
in its own units, ``D_v = s_v · P`` (s_v: the pair's baseline in reference baselines).

Shapes: proxy and keep (B, 1, H, W) (reference px; bool); scales view → (B,); a guide
(B, 2, H, W) = [disparity px of the pair, valid in {0, 1}] in the center's frame.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from online.proxy import ProxyConfig, multiscopic_proxy


def pair_guides(proxy: Tensor, keep: Tensor, scales: dict[str, Tensor],
                views) -> dict[str, Tensor]:
    """view → (B, 2, H, W) guide of that pair from the reference-px proxy."""
    valid = keep.to(proxy.dtype)
    out = {}
    for v in views:
        s = scales[v].to(proxy).view(-1, 1, 1, 1) if v in scales else 1.0
        out[v] = torch.cat([proxy * valid * s, valid], 1)
    return out


def drop_guide(keep: Tensor, p_all: float, p_block: float, block: int,
               generator: torch.Generator | None = None) -> Tensor:
    """Training dropout of the hint's mask (B, 1, H, W) bool: each sample loses the whole
    hint with probability ``p_all``, else each ``block``×``block`` tile with probability
    ``p_block``. The loss still sees the whole proxy: the net must fill the dropped tiles
    from the images and the hints around them, and work with no hint at all."""
    b, _, h, w = keep.shape
    dev = keep.device
    whole = torch.rand(b, 1, 1, 1, generator=generator) >= p_all
    tiles = torch.rand(b, 1, -(-h // block), -(-w // block), generator=generator) >= p_block
    tiles = F.interpolate(tiles.float(), scale_factor=block, mode="nearest")[..., :h, :w] > 0
    return keep & whole.to(dev) & tiles.to(dev)


# The proxy as a hint is denser than the proxy as a label: every pixel that passes the two
# pairs' cross-check (or one pair's left–right check, one-sided), without the texture filter
# and the erosion that keep training labels clean. A wrong hint costs one pixel (the guided
# stage re-anchors around it); a missing one leaves the net's own estimate, which is where the
# error is. Measured with the step-5400 weights (guided stage as built), label → hint config:
# Middlebury Bad-2 1.48 → 1.06 % (SGBM 1.55 %), ideal sim 1.53 → 0.94 % (2.24 %), hard sim
# 40.5 → 23.9 % (30.0 %).
GUIDE_PROXY = ProxyConfig(min_texture_std=0.0, erode=0)


def scene_guides(images: dict[str, np.ndarray], scales: dict[str, float],
                 cfg: ProxyConfig = GUIDE_PROXY) -> dict[str, Tensor]:
    """Inference: the proxy of one set of views (H, W, 3) uint8 (left/center/right; scales
    s_k) as each side pair's (1, 2, H, W) guide. Costs two SGBM runs (one with one side)."""
    proxy, keep = multiscopic_proxy(images, scales, cfg)
    return map_guides(proxy, keep, scales, [v for v in images if v != "center"])


def map_guides(proxy: np.ndarray, keep: np.ndarray, scales: dict[str, float],
               views) -> dict[str, Tensor]:
    """:func:`pair_guides` of one scene's (H, W) proxy (reference px) and keep mask, each
    view's scale s_v a float (1 when absent): view → (1, 2, H, W)."""
    return pair_guides(torch.from_numpy(proxy)[None, None], torch.from_numpy(keep)[None, None],
                       {v: torch.tensor([float(scales.get(v, 1.0))]) for v in views}, views)


def batch_guides(images: dict[str, np.ndarray], scales: dict[str, np.ndarray],
                 cfg: ProxyConfig = GUIDE_PROXY) -> dict[str, Tensor]:
    """:func:`scene_guides` of a batch: images view → (B, H, W, 3) uint8, scales view → (B,);
    returns view → (B, 2, H, W)."""
    n = next(iter(images.values())).shape[0]
    per = [scene_guides({v: a[b] for v, a in images.items()},
                        {v: float(np.asarray(s)[b]) for v, s in scales.items()}, cfg)
           for b in range(n)]
    return {v: torch.cat([g[v] for g in per], 0) for v in per[0]}
