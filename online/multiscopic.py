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

from online.losses import (
    mutual_gate_fractions,
    mutual_loss,
    photometric_loss,
    smoothness_loss,
    uncertain_l1_loss,
)
from online.proxy import proxy_fill_target, proxy_loss
from online.warp import warp_to_center
from rig.errors import ConfigError
from rig.views import reference_first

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
    # Coarse-to-fine schedule: from this optimizer step on, full resolution (level 1) joins the
    # pyramid. The pooled levels give the map its structure; the full-resolution photometric
    # term then teaches the refinement stages sub-pixel detail. None = never (the pyramid
    # alone); 0 = from the start.
    full_res_from_step: int | None = 2000
    # T_σ relative to the σ distribution: a pixel is uncertain when its log σ is at or above
    # this percentile of the batch's log σ (per map). None = the paper's fixed T_σ (t_sigma).
    # A fixed e splits nothing once the head has calibrated itself below it (measured: every
    # pixel "confident" after a few hundred steps, the gate reduced to plain |D_a − D_b|).
    t_sigma_percentile: float | None = 70.0
    # Multiscopic proxy distillation (online/proxy.py): weight of the robust L1 to the
    # cross-checked SGBM labels, at full resolution, wherever a batch carries them (the ring
    # buffer and `rigd train` compute them once per scene). 0 = the paper's loss exactly.
    # 0.5: the default weights' continuation run was trained with it (0.2 before it,
    # benchmarks/train_default.py); with the one-sided labels (ProxyConfig.one_sided) adapting
    # the step-2400 weights on the Middlebury triplets (200 steps) gave Bad-2 4.28 % at 0.5
    # against 4.7 % at 0.2 with cross-checked labels only
    w_proxy: float = 0.5
    # Proxy fill (online/proxy.py proxy_fill_loss): weight of the same robust L1 in the proxy's
    # holes, to the row's background fill of the kept labels (what the no-network baseline puts
    # there). 0 = off. The shipped weights trained their last leg with 0.025
    # (online/weights/README.md); fine-tuning keeps 0: with 0.025 adapting them on KITTI 2012
    # raised Bad-2 more (docs/RESULTS.md §0j: on a slanted road the row fill is wrong).
    w_proxy_fill: float = 0.0
    # Start-weights anchor (online/anchor.py): weight of the robust L1 from the net's disparity
    # to the disparity of the weights the trainer's first step started from, in the proxy's
    # holes (where the data has no say). 0 = off, fine-tuning included: at 0.1, 200 steps of
    # `rigd finetune --data` with the shipped weights no longer raised KITTI 2012's Bad-2
    # (checked 6.20 % against 6.41 without it, guided 5.87 against 5.93) but kept less of
    # KITTI 2015's gain (guided 7.31 against 7.22) and, on three views, all of the triplets'
    # (docs/RESULTS.md §0k)
    w_anchor: float = 0.0
    # ... on batches with both side views too (False: on a stereo pair's batches only; with a
    # view on each side the multiscopic terms see into the holes, online/anchor.py)
    anchor_multiscopic: bool = False
    # Supervised term (online/supervised.py) for batches that carry exact ground truth ("gt",
    # the sim's; synthetic pretraining, benchmarks/pretrain.py): w_supervised · (smooth-L1_β
    # + w_sup_nll · Laplacian NLL of log σ + sup_nll_offset, the disparity σ in px being
    # e^3 × the photometric σ: a 1 px error ~ a residual of e^-3). 0 = never (the online
    # loop, the paper's loss).
    w_supervised: float = 0.0
    sup_beta: float = 1.0
    w_sup_nll: float = 0.1
    sup_nll_offset: float = 3.0

    def levels(self, step: int | None) -> tuple[int, ...]:
        """The pyramid levels at optimizer step ``step`` (None: the configured pyramid)."""
        late = self.full_res_from_step
        if step is None or late is None or step < late or 1 in self.pyramid:
            return self.pyramid
        return (*self.pyramid, 1)

    def __post_init__(self) -> None:
        self.pyramid = tuple(int(p) for p in self.pyramid)
        if self.t_sigma_percentile is not None and not 0 < self.t_sigma_percentile < 100:
            raise ConfigError(f"loss t_sigma_percentile: expected in (0, 100) or null, got "
                              f"{self.t_sigma_percentile}")
        if self.w_proxy < 0 or self.w_proxy_fill < 0:
            raise ConfigError(f"loss w_proxy, w_proxy_fill: expected ≥ 0, got {self.w_proxy}, "
                              f"{self.w_proxy_fill}")
        if self.w_anchor < 0:
            raise ConfigError(f"loss w_anchor: expected ≥ 0 (0 = off), got {self.w_anchor}")
        if self.w_supervised < 0 or self.w_sup_nll < 0 or self.sup_beta < 0:
            raise ConfigError(f"loss w_supervised, w_sup_nll, sup_beta: expected ≥ 0, got "
                              f"{self.w_supervised}, {self.w_sup_nll}, {self.sup_beta}")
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
    views = reference_first(available)
    if not views:
        raise ValueError("expected at least one side view, got none")
    return views[:1] if mode == "2-images" else views


def view_scale(scales: dict[str, Tensor], view: str, like: Tensor) -> Tensor:
    """The (B, 1, 1, 1) factor from reference px to ``view``'s px (1 where ``scales`` has none)."""
    s = scales.get(view)
    if s is None:
        return torch.ones(like.shape[0], 1, 1, 1, dtype=like.dtype, device=like.device)
    s = torch.as_tensor(s, dtype=like.dtype, device=like.device).reshape(-1, 1, 1, 1)
    if s.shape[0] not in (1, like.shape[0]):
        raise ValueError(f"scales[{view!r}]: expected (B,) = ({like.shape[0]},), got {tuple(s.shape)}")
    return s


def multiscopic_loss(images: dict[str, Tensor], outputs: dict[str, tuple[Tensor, Tensor]],
                     scales: dict[str, Tensor], cfg: LossConfig, step: int | None = None,
                     proxy: tuple[Tensor, Tensor] | None = None) -> dict[str, Tensor]:
    """The total loss and its terms (unweighted), see the module docstring, averaged over the
    pyramid levels ``cfg.levels(step)``: at level p the images and log σ are average-pooled by
    p and the disparities pooled and divided by p (they are in px of the pooled image).

    proxy: (labels (B, 1, H, W) reference px, keep (B, 1, H, W) bool) from online/proxy.py;
    with ``cfg.w_proxy > 0`` a "proxy" term (full resolution) joins the total.
    Returns {"total", "photo", "unc", "mutual", "smooth"} as 0-d tensors, plus "proxy" when
    used and, in mode "full", the mutual gate's branch fractions "gate_both", "gate_one",
    "gate_none" (of pixels × pairs, averaged over levels; no gradient)."""
    if "center" not in images:
        raise ValueError(f"images: expected a 'center' view, got {sorted(images)}")
    by_level = {}
    h, w = images["center"].shape[-2:]
    # finest level first, each pooled from the finest one already pooled that divides it
    # (the mean of block means is the block mean: 2 → 4 → 8 reads the full-resolution maps
    # once, not once per level)
    pooled: dict[int, tuple[dict, dict]] = {1: (images, outputs)}
    for p in sorted(cfg.levels(step)):
        if p > 1 and (h // p < 2 or w // p < 2):
            raise ValueError(f"loss pyramid level {p}: images of {h}×{w} px are too small")
        base = max(q for q in pooled if p % q == 0)
        im, out = pooled[base]
        if p != base:
            f = p // base
            im = {k: F.avg_pool2d(v.float(), f) for k, v in im.items()}
            # disparities pooled unscaled (px of the full image) and divided by p below
            out = {k: (F.avg_pool2d(d.float(), f), F.avg_pool2d(s.float(), f))
                   for k, (d, s) in out.items()}
            pooled[p] = (im, out)
        if p > 1:
            out = {k: (d / p, s) for k, (d, s) in out.items()}
        by_level[p] = _loss_at_level(im, out, scales, cfg)
    levels = [by_level[p] for p in cfg.levels(step)]  # the configured order (stack, mean)
    terms = levels[0] if len(levels) == 1 else {
        k: torch.stack([lv[k] for lv in levels]).mean() for k in levels[0]}
    if cfg.w_proxy > 0 and proxy is not None:
        labels, keep = proxy
        views = loss_views(outputs, cfg.mode)
        terms["proxy"] = reference_l1(outputs, scales, views, labels.float(), keep)
        terms["total"] = terms["total"] + cfg.w_proxy * terms["proxy"]
        if cfg.w_proxy_fill > 0:
            target, holes = proxy_fill_target(labels, keep)  # once: the same for every view
            terms["proxy_fill"] = reference_l1(outputs, scales, views, target, holes)
            terms["total"] = terms["total"] + cfg.w_proxy_fill * terms["proxy_fill"]
    return terms


def reference_l1(outputs: dict[str, tuple[Tensor, Tensor]], scales: dict[str, Tensor],
                 views, target: Tensor | dict[str, Tensor], mask: Tensor) -> Tensor:
    """Mean over ``views`` of :func:`online.proxy.proxy_loss` (the robust L1 on ``mask``)
    between each view's disparity in reference px and ``target`` — one (B, 1, H, W) map of
    reference px for every view, or a map per view. mask: (B, 1, H, W) bool. 0-d tensor."""
    return torch.stack([
        proxy_loss(outputs[v][0].float() / view_scale(scales, v, outputs[v][0]),
                   target[v] if isinstance(target, dict) else target, mask)
        for v in views]).mean()


def quantile_rows(x: Tensor, q: float) -> Tensor:
    """The ``q``-quantile (0..1) of each row of ``x`` (B, N), linearly interpolated between
    order statistics as ``torch.quantile`` does. By selection (``kthvalue``, O(N)) instead of
    a full sort: 62 → 8 ms for a 256×512 pair of maps on one thread."""
    n = x.shape[1]
    pos = q * (n - 1)
    lo = int(math.floor(pos))
    frac = pos - lo
    v_lo = x.kthvalue(lo + 1, dim=1).values
    if frac == 0.0 or lo + 1 >= n:
        return v_lo
    v_hi = x.kthvalue(lo + 2, dim=1).values
    return torch.lerp(v_lo, v_hi, torch.as_tensor(frac, dtype=x.dtype, device=x.device))


def _threshold(log_sigma: Tensor, cfg: LossConfig) -> Tensor | float:
    """T_σ for a pair of maps, from their log σ side by side (B, 1, H, 2W): the paper's fixed
    ``cfg.t_sigma``, or e^(the ``cfg.t_sigma_percentile``-th percentile of each sample's log σ
    over both maps) as a (B, 1, 1, 1) tensor (no gradient). One threshold for both maps keeps
    the gate's meaning: at a pixel the map with the larger σ is the one that learns."""
    if cfg.t_sigma_percentile is None:
        return cfg.t_sigma
    q = quantile_rows(log_sigma.detach().flatten(1).float(), cfg.t_sigma_percentile / 100.0)
    # pixels AT the percentile count as confident (a flat σ map, e.g. an untrained head,
    # must not be all "uncertain"): the threshold sits just above q (1e-4 in log σ, above the
    # float rounding of the exp/log round trip)
    q = q + 1e-4
    return torch.exp(q).view(-1, 1, 1, 1)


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
        ref[v] = (d.float() / view_scale(scales, v, d), s.float())

    warps, sigmas = [], []
    for src in views:  # the disparity that warps
        d_ref, log_sigma = ref[src]
        for img_view in views:  # the image that is warped
            if img_view != src and not cfg.uses_cross:
                continue
            disp = d_ref * view_scale(scales, img_view, d_ref)
            warps.append(warp_to_center(images[img_view].float(), disp, img_view))
            sigmas.append(log_sigma)
    # every warp against the center in one batch (P·B images): the mean over it is the mean
    # of the P per-warp means (same sizes), in one SSIM call with the center's moments
    # filtered once (the loss's forward + backward at 256×512: 316 → 284 ms on one thread)
    warped = torch.cat(warps, 0)
    zero = center.new_zeros(())
    terms = {
        "photo": photometric_loss(warped, center, cfg.ssim_window),
        "unc": (uncertain_l1_loss(warped, center.repeat(len(warps), 1, 1, 1),
                                  torch.cat(sigmas, 0))
                if cfg.uses_uncertainty else zero),
        "mutual": zero,
        "smooth": torch.stack([
            smoothness_loss(outputs[v][0].float(), center, cfg.smooth_k, cfg.smooth_threshold,
                            cfg.smooth_gamma) for v in views
        ]).sum(),
    }
    if cfg.uses_mutual and len(views) > 1:
        pairs, gates = [], []
        for a, b in combinations(views, 2):
            t = _threshold(torch.cat([ref[a][1], ref[b][1]], -1), cfg)
            pairs.append(mutual_loss(ref[a][0], ref[a][1], ref[b][0], ref[b][1], t,
                                     uncertainty_aware=cfg.uses_uncertainty))
            if cfg.uses_uncertainty:
                gates.append(mutual_gate_fractions(ref[a][1], ref[b][1], t))
        terms["mutual"] = torch.stack(pairs).mean()
        if gates:
            for k in gates[0]:
                terms[f"gate_{k}"] = torch.stack([g[k] for g in gates]).mean()
    terms["total"] = (cfg.w_photo * terms["photo"] + cfg.w_unc * terms["unc"]
                      + cfg.w_mutual * terms["mutual"] + cfg.w_smooth * terms["smooth"])
    return terms
