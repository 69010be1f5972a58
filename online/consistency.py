"""The network's own left–right check: a side pair matched both ways, and the center pixels
whose two estimates disagree replaced by the row's background fill of the agreeing ones.

Why: where the net matches center→right alone, a background pixel hidden in the right view has
no match, and the net bleeds the foreground into it (an over-estimate at the depth edge: on the
held-out Middlebury 2014 Motorcycle, 8.4 of the unguided net's 14.0 Bad-2 points sit at depth
edges, 9.4 of them over-estimates). Matching the other way (the side view as reference, the
center as its match) and keeping only the pixels both directions agree on is StereoSGBM's own
``disp12MaxDiff`` check; the fill is the one SGBM's holes get (``online.refine.row_fill``), so
the unguided net is compared with SGBM on the same post-processing.

Convention (DESIGN.md, online/warp.py): for a center pixel ``u`` with disparity ``D_c(u)`` its
match in the side view lies at ``u + sign·D_c(u)`` (sign −1 for the right view, +1 for the
left); the side view's own map ``D_s`` (its pixels as reference, the center as their match)
should give ``D_s(u + sign·D_c(u)) ≈ D_c(u)``. Shapes: (B, 1, H, W), px of the pair's baseline.
"""

from __future__ import annotations

import cv2
import torch
from torch import Tensor

from online.fusion import fuse_sides
from online.refine import row_fill
from online.sgbm import SPECKLE_RANGE_PX, SPECKLE_WINDOW
from online.warp import VIEW_GEOMETRY, inside_mask, sample_shifted

# the reversed pair of each side view: the side image takes the center's place, and the
# center image the place of the view on the side opposite (the net matches "left" by mirroring)
REVERSED = {"right": "left", "left": "right"}
# The default threshold, px of the pair: chosen on the sim's validation scenes alone (seed 777,
# ideal and hard; 0.5 / 1 / 2 px, mean center→right Bad-2 18.46 / 18.38 / 18.38 against 18.52
# unchecked; benchmarks/results/lr_check_sim.json), then scored once on the held-out sets
# (docs/RESULTS.md §0h)
DEFAULT_TAU = 2.0
# added to a failing side's log σ: far above any σ the net predicts (|log σ| ≤ LOG_SIGMA_LIMIT)
PENALTY = 1e3


def lr_consistent(disp: Tensor, disp_back: Tensor, view: str, tau: float) -> Tensor:
    """(B, 1, H, W) bool: True where the center→``view`` disparity ``disp`` and the
    ``view``→center disparity ``disp_back`` (the side view as reference), sampled at each
    center pixel's match, differ by at most ``tau`` px; also True where the match falls outside
    the side image (nothing to check against: the estimate is kept). disp, disp_back: (B, 1, H,
    W) px, ≥ 0."""
    if view not in REVERSED:
        raise ValueError(f"view: expected 'right' or 'left', got {view!r}")
    if disp.shape != disp_back.shape:
        raise ValueError(f"expected disp and disp_back of one shape, got {tuple(disp.shape)} "
                         f"and {tuple(disp_back.shape)}")
    if tau <= 0:
        raise ValueError(f"tau: expected > 0 px, got {tau}")
    sign = VIEW_GEOMETRY[view][1]
    offset = sign * disp
    back = sample_shifted(disp_back, offset)
    return ((back - disp).abs() <= tau) | ~inside_mask(offset)


def speckles(disp: Tensor, valid: Tensor, window: int = SPECKLE_WINDOW,
             range_px: float = SPECKLE_RANGE_PX) -> Tensor:
    """(B, 1, H, W) bool: True on the ``valid`` pixels of ``disp`` (both (B, 1, H, W), px) that
    lie in a speckle — a 4-connected region whose neighbours differ by at most ``range_px``
    and that has fewer than ``window`` pixels: OpenCV's ``filterSpeckles``, the filter
    StereoSGBM applies to its own output (online/sgbm.py), at 1/16 px as SGBM's fixed point.
    The invalid pixels bound the regions. window 0: none."""
    out = torch.zeros_like(valid)
    if window <= 0:
        return out
    invalid = -16  # below every disparity the net gives (≥ 0)
    d16 = torch.round(disp.detach().float() * 16).clamp(-32767, 32767).to(torch.int16).cpu().numpy()
    ok = valid.cpu().numpy()
    for b in range(d16.shape[0]):
        img = d16[b, 0].copy()
        img[~ok[b, 0]] = invalid
        cv2.filterSpeckles(img, invalid, int(window), int(round(range_px * 16)))
        out[b, 0] = torch.from_numpy((img == invalid) & ok[b, 0])
    return out


def checked_sides(preds: dict[str, tuple[Tensor, Tensor]],
                  back: dict[str, Tensor], tau: float) -> tuple[dict[str, tuple[Tensor, Tensor]], Tensor]:
    """(preds with each side's log σ raised by :data:`PENALTY` where it fails its check, the
    (B, 1, H, W) bool mask of center pixels that pass in at least one side): the input of
    ``online.fusion.fuse_sides``, so that a pixel hidden in one side view takes the other side's
    estimate when that one passes. preds: view → (disp, log σ), each (B, 1, H, W), px of the
    view's pair; back: view → that view's reversed-pair disparity (B, 1, H, W) px."""
    out, any_ok = {}, None
    for view, (d, s) in preds.items():
        ok = lr_consistent(d, back[view], view, tau)
        out[view] = (d, torch.where(ok, s, s + PENALTY))
        any_ok = ok if any_ok is None else any_ok | ok
    return out, any_ok


def checked_match(match, center: Tensor, sides: dict[str, Tensor], tau: float,
                  scales: dict[str, float] | None = None,
                  speckle_window: int = SPECKLE_WINDOW) -> tuple[Tensor, Tensor, Tensor]:
    """(disparity reference px, log σ, kept) of ``center`` against ``sides`` (view → image,
    each (B, 3, H, W)) with the left–right check: every side pair matched both ways, the pairs
    fused as ``online.fusion.fuse_sides`` does among the sides that pass, then StereoSGBM's
    speckle filter (:func:`speckles`, regions under ``speckle_window`` px; 0 = off), and the
    pixels that pass in no side or sit in a speckle (``kept`` False) given the row's background
    fill of the kept ones (``online.refine.row_fill``) — SGBM's own post-processing and fill.
    ``match(center, sides)`` → view → (disp px, log σ) is the net's matcher (``Trainer.predict``
    without hints); twice the matches of one plain call. scales: view → s_k as in fuse_sides."""
    preds = match(center, sides)
    back = {v: match(img, {REVERSED[v]: center})[REVERSED[v]][0] for v, img in sides.items()}
    checked, passed = checked_sides(preds, back, tau)
    disp, log_sigma = fuse_sides(checked, scales)
    # where no side passed, every side carried the penalty: take it off again
    log_sigma = torch.where(passed, log_sigma, log_sigma - PENALTY)
    kept = passed & ~speckles(disp, passed, speckle_window)
    return row_fill(disp, kept), log_sigma, kept


def net_matcher(net, min_width: int | None = None):
    """The unguided matcher :func:`checked_match` asks for, of a bare network:
    ``match(center, sides)`` → view → (disp px, log σ) by ``online.network.match_many`` without
    hints (``min_width`` as there)."""
    from online.network import match_many  # the network module does not need this one

    def match(center: Tensor, sides: dict[str, Tensor]) -> dict[str, tuple[Tensor, Tensor]]:
        return match_many(net, center, sides, None, min_width=min_width)

    return match


def trainer_matcher(trainer, **predict_kw):
    """The same matcher of a trainer: ``match(center, sides)`` by ``Trainer.predict`` without
    hints (``predict_kw``: its ``auto_scale``, ``min_width``)."""

    def match(center: Tensor, sides: dict[str, Tensor]) -> dict[str, tuple[Tensor, Tensor]]:
        return trainer.predict({"center": center, **sides}, **predict_kw)

    return match


class MemoMatcher:
    """A matcher (``match(center, sides)`` → view → (disp, log σ)) that keeps its answers per
    (center image, view, side image), each side matched alone: the plain output and the checked
    one (any number of τ) of a scene then cost its matches once. The images are held with the
    answers, so a freed tensor's id can never hit another's entry."""

    def __init__(self, match):
        self.match = match
        self.seen: dict[tuple[int, str, int], tuple[Tensor, Tensor, tuple[Tensor, Tensor]]] = {}

    def __call__(self, center: Tensor, sides: dict[str, Tensor]) -> dict[str, tuple[Tensor, Tensor]]:
        out = {}
        for view, img in sides.items():
            key = (id(center), view, id(img))
            hit = self.seen.get(key)
            if hit is None or hit[0] is not center or hit[1] is not img:
                hit = (center, img, self.match(center, {view: img})[view])
                self.seen[key] = hit
            out[view] = hit[2]
        return out
