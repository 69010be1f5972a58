"""One center disparity from the rig's side pairs: each pixel keeps the pair with the smaller
predicted σ.

On a three-camera rig a background pixel beside a foreground edge is hidden in the right view
on one side of the object and in the left view on the other; the pair that sees it predicts it
with a smaller σ (the uncertainty-aware terms of the loss teach exactly that). Measured with
the step-2400 default weights: ideal sim Bad-2 8.3 → 7.2 %, hard sim EPE 6.4 → 5.7 px,
Middlebury Bad-2 6.35 → 6.07 % (docs/RESULTS.md §0).

Shapes: disparity and log σ (B, 1, H, W); disparities in px of each pair's own baseline, the
result in px of the reference baseline (``scales``: view → s_k, 1 for the reference pair).
"""

from __future__ import annotations

import torch
from torch import Tensor


def fuse_sides(preds: dict[str, tuple[Tensor, Tensor]],
               scales: dict[str, float] | None = None) -> tuple[Tensor, Tensor]:
    """(disparity reference px, log σ) of the side views in ``preds`` (view → (disp, log σ)):
    per pixel the view with the smaller log σ; ties go to the first view in ``preds``. One
    view → that view's maps, rescaled."""
    if not preds:
        raise ValueError("preds: expected at least one side view, got none")
    scales = scales or {}
    disp = log_sigma = None
    for view, (d, s) in preds.items():
        d = d / float(scales.get(view, 1.0))
        if disp is None:
            disp, log_sigma = d, s
            continue
        better = s < log_sigma
        disp = torch.where(better, d, disp)
        log_sigma = torch.where(better, s, log_sigma)
    return disp, log_sigma
