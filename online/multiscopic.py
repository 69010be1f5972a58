"""The combined self-supervised multiscopic loss  L = λ1·L_P + λ2·L_σ + λ3·L_M + λ4·L_S.

Inputs: ``images`` view → (B, 3, H, W); ``outputs`` side view k → (D_k, s_k = log σ_k) of the
center view for the center–k pair, D_k in that pair's own px; ``scales`` view → (B,)
s_k = baseline_k / baseline_ref. Every estimate is brought to reference px (D_k / s_k) and can
warp every side image j with D_ref · s_j: for a left/center/right rig that gives the paper's
four cross warps I_cl^l, I_cl^r, I_cr^r, I_cr^l (warped image, disparity source).

Ablation rows of the paper (Table "Ablation study"), ``LossConfig.mode``:

| mode            | L_P pairs                     | L_σ | L_M                    |
| --------------- | ----------------------------- | --- | ---------------------- |
| "2-images"      | reference view only (I_cr^r)  | –   | –                      |
| "3-no-cross"    | each view by its own D        | –   | –                      |
| "cross"         | every view by every D         | –   | –                      |
| "cross+mutual"  | every view by every D         | –   | |D_l − D_r| everywhere |
| "full"          | every view by every D         | yes | uncertainty-aware      |

L_S (regulariser, not an ablation column) is in every row; it sums over the side views'
maps as the paper's four-term formula does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import combinations

import torch
import torch.nn.functional as F
from torch import Tensor

from online.losses import mutual_loss, photometric_loss, smoothness_loss, uncertain_l1_loss
from online.warp import warp_to_center
from rig.errors import ConfigError

MODES = ("2-images", "3-no-cross", "cross", "cross+mutual", "full")


@dataclass
class LossConfig:
    """Weights and switches. λ1..λ4 of the paper = w_photo, w_unc, w_mutual, w_smooth."""

    mode: str = "full"
    w_photo: float = 1.0  # λ1 · L_P (cross photometric, SSIM)
    w_unc: float = 0.01  # λ2 · L_σ (uncertainty-aware L1)
    w_mutual: float = 0.03  # λ3 · L_M (mutual supervision)
    w_smooth: float = 0.03  # λ4 · L_S (edge-aware smoothness)
    t_sigma: float = math.e  # T_σ: σ ≥ T_σ is "uncertain"
    ssim_window: int = 5
    smooth_k: float = 10.0
    smooth_threshold: float = 0.5
    smooth_gamma: float = 10.0
    # Image-pyramid levels (pooling factors) at which the whole loss is evaluated and averaged.
    # (1,) is the paper (full resolution only). At full resolution alone the photometric loss
    # of a high-frequency texture has a local minimum every texel, and training from scratch
    # settles on a flat disparity map (measured: EPE stuck at ~2.2 px on 160×120 sim scenes, the
    # map's spread shrinking to 5 % of the truth's); on pooled images the landscape is smooth
    # enough to pull the soft-argmin towards the true match (EPE 0.88 px after 240 steps with
    # (8, 4, 2), 0.93 px with (4,), 2.0 px with (1, 2, 4) — the full-resolution term still
    # dragging it flat). See docs/RESULTS.md.
    pyramid: tuple[int, ...] = (8, 4, 2)

    def __post_init__(self) -> None:
        self.pyramid = tuple(int(p) for p in self.pyramid)
        if not self.pyramid or any(p < 1 for p in self.pyramid):
            raise ConfigError(f"loss pyramid: expected pooling factors ≥ 1, got {self.pyramid}")
        if self.mode not in MODES:
            raise ConfigError(f"loss mode: expected one of {list(MODES)}, got {self.mode!r}")
        if self.t_sigma <= 0:
            raise ConfigError(f"loss t_sigma: expected > 0, got {self.t_sigma}")

    @property
    def uses_uncertainty(self) -> bool:
        return self.mode == "full"

    @property
    def uses_mutual(self) -> bool:
        return self.mode in ("cross+mutual", "full")

    @property
    def uses_cross(self) -> bool:
        return self.mode in ("cross", "cross+mutual", "full")


def loss_views(available, mode: str) -> list[str]:
    """The side views a mode trains on: "2-images" keeps only the reference (``right`` if
    present, else the first); every other mode all of them."""
    views = [v for v in ("right", "left", "bottom", "top") if v in available]
    views += sorted(v for v in available if v not in views)
    if not views:
        raise ValueError("expected at least one side view, got none")
    return views[:1] if mode == "2-images" else views


def _scale(scales: dict[str, Tensor], view: str, like: Tensor) -> Tensor:
    s = scales.get(view)
    if s is None:
        return torch.ones(like.shape[0], 1, 1, 1, dtype=like.dtype, device=like.device)
    s = torch.as_tensor(s, dtype=like.dtype, device=like.device).reshape(-1, 1, 1, 1)
    if s.shape[0] not in (1, like.shape[0]):
        raise ValueError(f"scales[{view!r}]: expected (B,) = ({like.shape[0]},), got {tuple(s.shape)}")
    return s


def multiscopic_loss(images: dict[str, Tensor], outputs: dict[str, tuple[Tensor, Tensor]],
                     scales: dict[str, Tensor], cfg: LossConfig) -> dict[str, Tensor]:
    """The total loss and its terms (unweighted), see the module docstring, averaged over the
    pyramid levels ``cfg.pyramid``: at level p the images and log σ are average-pooled by p and
    the disparities pooled and divided by p (they are in px of the pooled image).
    Returns {"total", "photo", "unc", "mutual", "smooth"} as 0-d tensors."""
    if "center" not in images:
        raise ValueError(f"images: expected a 'center' view, got {sorted(images)}")
    levels = []
    for p in cfg.pyramid:
        if p == 1:
            levels.append(_loss_at_level(images, outputs, scales, cfg))
            continue
        h, w = images["center"].shape[-2:]
        if h // p < 2 or w // p < 2:
            raise ValueError(f"loss pyramid level {p}: images of {h}×{w} px are too small")
        im = {k: F.avg_pool2d(v.float(), p) for k, v in images.items()}
        out = {k: (F.avg_pool2d(d.float(), p) / p, F.avg_pool2d(s.float(), p))
               for k, (d, s) in outputs.items()}
        levels.append(_loss_at_level(im, out, scales, cfg))
    if len(levels) == 1:
        return levels[0]
    return {k: torch.stack([lv[k] for lv in levels]).mean() for k in levels[0]}


def _loss_at_level(images: dict[str, Tensor], outputs: dict[str, tuple[Tensor, Tensor]],
                   scales: dict[str, Tensor], cfg: LossConfig) -> dict[str, Tensor]:
    """The loss at one resolution (the paper's formula)."""
    if "center" not in images:
        raise ValueError(f"images: expected a 'center' view, got {sorted(images)}")
    center = images["center"].float()
    views = loss_views(outputs, cfg.mode)
    for v in views:
        if v not in images:
            raise ValueError(f"images: expected view {v!r} (it has an output), got {sorted(images)}")
    # each estimate in reference px, with its log σ
    ref = {}
    for v in views:
        d, s = outputs[v]
        ref[v] = (d.float() / _scale(scales, v, d), s.float())

    photo, unc, n_pairs = [], [], 0
    for src in views:  # the disparity that warps
        d_ref, log_sigma = ref[src]
        for img_view in views:  # the image that is warped
            if img_view != src and not cfg.uses_cross:
                continue
            disp = d_ref * _scale(scales, img_view, d_ref)
            warped = warp_to_center(images[img_view].float(), disp, img_view)
            photo.append(photometric_loss(warped, center, cfg.ssim_window))
            if cfg.uses_uncertainty:
                unc.append(uncertain_l1_loss(warped, center, log_sigma))
            n_pairs += 1
    zero = center.new_zeros(())
    terms = {
        "photo": torch.stack(photo).mean(),
        "unc": torch.stack(unc).mean() if unc else zero,
        "mutual": zero,
        "smooth": torch.stack([
            smoothness_loss(outputs[v][0].float(), center, cfg.smooth_k, cfg.smooth_threshold,
                            cfg.smooth_gamma) for v in views
        ]).sum(),
    }
    if cfg.uses_mutual and len(views) > 1:
        pairs = [
            mutual_loss(ref[a][0], ref[a][1], ref[b][0], ref[b][1], cfg.t_sigma,
                        uncertainty_aware=cfg.uses_uncertainty)
            for a, b in combinations(views, 2)
        ]
        terms["mutual"] = torch.stack(pairs).mean()
    terms["total"] = (cfg.w_photo * terms["photo"] + cfg.w_unc * terms["unc"]
                      + cfg.w_mutual * terms["mutual"] + cfg.w_smooth * terms["smooth"])
    return terms
