"""The start-weights anchor of a fine-tuning run: where the proxy is silent, stay near the start.

Why: the self-supervised loss has no say where the image has no texture — the photometric term
is flat there, smoothness only asks for a smooth map — and the proxy (online/proxy.py) keeps no
label there either. 200 steps of ``rigd finetune --data`` on KITTI 2012's four frames raised
Bad-2 in the hint's low-texture holes of one frame from 4 to 22 % (docs/RESULTS.md §0j) while
every label-free signal fell: the net wandered where nothing held it. A pretrained net is
better than a random walk there, so the anchor keeps it: a robust L1 from each side view's
disparity to what the run's start weights predict for the same crop, on the pixels the proxy
does not keep (its holes). Where the proxy keeps a label, its term rules alone, so the anchor
does not slow down what the rig's data can teach. A knowledge-distillation regulariser (the
start weights as a frozen teacher, Li & Hoiem's learning without forgetting), restricted to
where the data has nothing to say.

Which batches: only those of a stereo pair (one side view). Anchoring every hole at 0.1 took
the whole gain of adapting on the Middlebury triplets (Bad-2 1.76 → 1.68 % instead of → 1.19;
the holes of the texture filter alone, 1.78): with a view on each side the multiscopic terms
do see into the proxy's holes — an occlusion in one side view is visible in the other, and the
(8, 4, 2) loss pyramid finds texture a 9×9 box does not — and adapting there *is* the gain. A
pair has no second opinion in a hole (docs/RESULTS.md §0k).

Off by default (``LossConfig.w_anchor = 0``), fine-tuning included. On a pair it fixed KITTI
2012 (adapted Bad-2 6.20 % against 6.41 without it; guided 5.87, not raised, against 5.93) but
on KITTI 2015 it kept less of the adaptation's gain (guided 7.31 against 7.22): no general win
on two views, by a rule written before that set was run. Turn it on (``finetune.loss.w_anchor:
0.1``) for a stereo rig whose scenes are mostly textureless, and judge it on your own data.

Maps: (B, 1, H, W); disparities in px of each view's own baseline, converted to reference px
with the batch's scales as the proxy term does.
"""

from __future__ import annotations

from torch import Tensor

from online.multiscopic import reference_l1, view_scale


def anchor_loss(outputs: dict[str, tuple[Tensor, Tensor]], start: dict[str, tuple[Tensor, Tensor]],
                scales: dict[str, Tensor], holes: Tensor, views: list[str]) -> Tensor:
    """Mean over ``views`` of the Charbonnier L1 between the net's disparity and the start
    weights' (no gradient through ``start``) on ``holes``, in reference px (0-d tensor).

    outputs, start: view → (disparity px, log σ), each (B, 1, H, W); holes: (B, 1, H, W) bool,
    the pixels to anchor (the proxy's not-kept pixels, or all)."""
    missing = [v for v in views if v not in outputs or v not in start]
    if missing:
        raise ValueError(f"anchor: views {missing} have no output from both nets; got "
                         f"{sorted(outputs)} and {sorted(start)}")
    target = {v: start[v][0].detach().float() / view_scale(scales, v, start[v][0].float())
              for v in views}
    return reference_l1(outputs, scales, views, target, holes)
