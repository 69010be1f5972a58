"""Pixel-accurate warping of a side view into the center view along the rig axis.

Convention (DESIGN.md): for a center pixel ``u`` with reference disparity ``D``,
``I_c(u, v) ≈ I_r(u − D·s_r, v) ≈ I_l(u + D·s_l, v)`` and, for a cross rig, along rows:
``I_c(u, v) ≈ I_b(u, v − D·s_b) ≈ I_t(u, v + D·s_t)``. Sampling uses ``grid_sample`` with
``align_corners=True`` and the normalisation ``x / (W − 1)``, so pixel centres map exactly onto
grid coordinates; a constant integer offset reproduces an exact integer shift (tested).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

# view → (axis, sign): the sample position is u + sign · D · s along that axis
VIEW_GEOMETRY: dict[str, tuple[str, float]] = {
    "right": ("x", -1.0),
    "left": ("x", 1.0),
    "bottom": ("y", -1.0),
    "top": ("y", 1.0),
}


def _check(img: Tensor, offset: Tensor) -> None:
    if img.ndim != 4:
        raise ValueError(f"expected image (B, C, H, W), got {tuple(img.shape)}")
    b, _, h, w = img.shape
    if offset.shape != (b, 1, h, w):
        raise ValueError(f"expected offset (B, 1, H, W) = {(b, 1, h, w)}, got {tuple(offset.shape)}")
    if h < 2 or w < 2:
        raise ValueError(f"expected H, W ≥ 2, got {h}×{w}")


def sample_shifted(img: Tensor, offset: Tensor, axis: str = "x") -> Tensor:
    """out(u, v) = img(u + offset(u, v), v) for axis "x" (or img(u, v + offset) for "y"),
    bilinear, edge pixels repeated outside the image.

    img: (B, C, H, W); offset: (B, 1, H, W) in px. Returns (B, C, H, W) of img's dtype.
    """
    _check(img, offset)
    if axis not in ("x", "y"):
        raise ValueError(f"expected axis 'x' or 'y', got {axis!r}")
    b, _, h, w = img.shape
    ys = torch.arange(h, device=img.device, dtype=img.dtype).view(1, h, 1).expand(b, h, w)
    xs = torch.arange(w, device=img.device, dtype=img.dtype).view(1, 1, w).expand(b, h, w)
    off = offset[:, 0].to(img.dtype)
    if axis == "x":
        xs = xs + off
    else:
        ys = ys + off
    # align_corners=True: −1 and +1 are the centres of the first and last pixel
    grid = torch.stack([2.0 * xs / (w - 1) - 1.0, 2.0 * ys / (h - 1) - 1.0], dim=-1)
    return F.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=True)


def inside_mask(offset: Tensor, axis: str = "x") -> Tensor:
    """(B, 1, H, W) bool: True where u + offset lies inside [0, W − 1] (or rows for "y")."""
    _, _, h, w = offset.shape
    n = w if axis == "x" else h
    idx = torch.arange(n, device=offset.device, dtype=offset.dtype)
    idx = idx.view(1, 1, 1, n) if axis == "x" else idx.view(1, 1, n, 1)
    pos = idx + offset
    return (pos >= 0) & (pos <= n - 1)


def warp_to_center(side: Tensor, disparity: Tensor, view: str) -> Tensor:
    """Synthesise the center view from ``side`` with disparity in **that view's own px**
    (``D·s_view``): right → I_r(u − D), left → I_l(u + D), bottom/top along rows.

    side: (B, C, H, W); disparity: (B, 1, H, W) px. Returns (B, C, H, W).
    """
    if view not in VIEW_GEOMETRY:
        raise ValueError(f"expected a side view in {sorted(VIEW_GEOMETRY)}, got {view!r}")
    axis, sign = VIEW_GEOMETRY[view]
    return sample_shifted(side, sign * disparity, axis)
