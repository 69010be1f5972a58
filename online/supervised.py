"""Supervised disparity loss for synthetic pretraining on the sim's exact ground truth.

    L_sup = mean_valid smooth_L1_β(D − D*)                         (disparity, px)
    L_nll = mean_valid |D̂ − D*| · e^(−s) + s                       (Laplacian NLL, s = log σ)

over the pixels where the ground truth D* is known (> 0, finite, and within the net's range).
L_sup teaches the disparity: smooth-L1 (quadratic below β px, linear above) is robust to the
few pixels where the net is far off (edges, occlusions) yet has a gradient that fades at the
optimum, as in MADNet / PSMNet pretraining. L_nll is the negative log-likelihood of a Laplace
distribution of scale σ (constant log 2 dropped); its minimum over s is at σ = |D − D*|, so the
net's log σ head learns its own disparity error (px). D̂ is D detached by default: the
disparity is taught by L_sup alone, L_nll only calibrates σ (an undetached NLL down-weights the
disparity loss wherever σ is large, which lets the net give up on hard pixels).

Shapes: disparity, log σ, ground truth and valid mask all (B, 1, H, W); disparities in px of
the pair (reference px times the pair's scale s_k: :func:`supervised_terms` divides by it).
The net's log σ is already soft-clamped to ±LOG_SIGMA_LIMIT (online/network.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def _check(name: str, x: Tensor, like: Tensor | None = None) -> None:
    if not isinstance(x, Tensor) or x.dim() != 4 or x.shape[1] != 1:
        shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
        raise ValueError(f"{name}: expected a (B, 1, H, W) tensor, got {shape}")
    if like is not None and x.shape != like.shape:
        raise ValueError(f"{name}: expected shape {tuple(like.shape)}, got {tuple(x.shape)}")


def gt_valid(gt: Tensor, max_disp: float | None = None) -> Tensor:
    """(B, 1, H, W) bool: ground truth known (finite, > 0) and, if given, below max_disp px."""
    ok = torch.isfinite(gt) & (gt > 0)
    if max_disp is not None:
        ok &= gt < max_disp
    return ok


def _masked_mean(x: Tensor, valid: Tensor) -> Tensor:
    # with no valid pixel the loss is 0 with a gradient path (x · 0), not NaN
    w = valid.to(x.dtype)
    return (x * w).sum() / w.sum().clamp(min=1.0)


def smooth_l1_disparity(disp: Tensor, gt: Tensor, valid: Tensor | None = None,
                        beta: float = 1.0) -> Tensor:
    """Mean smooth-L1 (Huber / β) of disp − gt (px) over ``valid`` (default gt_valid(gt)): a 0-d
    tensor in px. beta: the quadratic zone's half-width (px); 0 gives plain L1."""
    _check("disp", disp)
    _check("gt", gt, disp)
    valid = gt_valid(gt) if valid is None else valid
    _check("valid", valid, disp)
    if beta < 0:
        raise ValueError(f"beta: expected ≥ 0, got {beta}")
    # nan_to_num: unknown ground truth may be NaN or inf, masked out below but not in 0 · NaN
    per = F.smooth_l1_loss(disp, torch.nan_to_num(gt, 0.0, 0.0, 0.0), reduction="none",
                           beta=beta)
    return _masked_mean(per, valid)


def laplacian_nll(disp: Tensor, log_sigma: Tensor, gt: Tensor, valid: Tensor | None = None,
                  detach_disparity: bool = True, offset: float = 0.0) -> Tensor:
    """Mean of |D − D*|·e^(−s) + s over ``valid`` with s = log σ + ``offset`` (module
    docstring): a 0-d tensor; its minimum over s at each pixel is 1 + log|D − D*|.

    offset: log of the disparity σ (px) per unit of the net's σ. The net's σ also scales the
    photometric residual of the self-supervised L_σ (images in [0, 1]: σ ≈ e^−3 where a
    disparity is about 1 px off); without an offset the two terms pull log σ ~3 apart."""
    _check("disp", disp)
    _check("log_sigma", log_sigma, disp)
    _check("gt", gt, disp)
    valid = gt_valid(gt) if valid is None else valid
    _check("valid", valid, disp)
    d = disp.detach() if detach_disparity else disp
    err = (d - torch.nan_to_num(gt, 0.0, 0.0, 0.0)).abs()
    s = log_sigma + offset
    return _masked_mean(err * torch.exp(-s) + s, valid)


@dataclass(frozen=True)
class SupervisedConfig:
    """beta: smooth-L1 zone (px); w_nll: weight of L_nll against L_sup; max_disp: reference
    px above which the ground truth is ignored (the net cannot output it; None = all);
    nll_offset: :func:`laplacian_nll`'s offset."""

    beta: float = 1.0
    w_nll: float = 0.1
    max_disp: float | None = None
    detach_disparity: bool = True
    nll_offset: float = 0.0


def supervised_terms(outputs: dict[str, tuple[Tensor, Tensor]], gt: Tensor,
                     scales: dict[str, Tensor] | None = None,
                     cfg: SupervisedConfig = SupervisedConfig()) -> dict[str, Tensor]:
    """The supervised terms over every side view's estimate of the center view.

    outputs: side view k → (D_k (B, 1, H, W) px of the pair, log σ_k (B, 1, H, W));
    gt: (B, 1, H, W) reference px (0 = unknown); scales: view → (B,) s_k (default 1).
    Returns {"sup": mean L_sup, "sup_nll": mean L_nll, "sup_total": L_sup + w_nll·L_nll,
    "sup_epe": mean |D − D*| (px, no gradient: a training-time readout)}, each 0-d, averaged
    over the side views.
    """
    if not outputs:
        raise ValueError("outputs: expected at least one side view, got none")
    gt = gt.to(torch.promote_types(gt.dtype, torch.float32))
    valid = gt_valid(gt, cfg.max_disp)
    sup, nll, epe = [], [], []
    for v, (d, s) in outputs.items():
        # fp32 at least (bf16 outputs of an autocast forward), float64 kept (gradcheck)
        dtype = torch.promote_types(d.dtype, torch.float32)
        scale = torch.ones((), dtype=dtype, device=d.device)
        if scales is not None and v in scales:
            scale = torch.as_tensor(scales[v], dtype=dtype, device=d.device).reshape(-1, 1, 1, 1)
        # both to reference px: D / s_k, and σ / s_k (log σ − log s_k)
        d_ref = d.to(dtype) / scale
        s_ref = s.to(dtype) - torch.log(scale)
        sup.append(smooth_l1_disparity(d_ref, gt, valid, cfg.beta))
        nll.append(laplacian_nll(d_ref, s_ref, gt, valid, cfg.detach_disparity, cfg.nll_offset))
        with torch.no_grad():
            epe.append(_masked_mean((d_ref - torch.nan_to_num(gt, 0.0, 0.0, 0.0)).abs(), valid))
    terms = {"sup": torch.stack(sup).mean(), "sup_nll": torch.stack(nll).mean(),
             "sup_epe": torch.stack(epe).mean()}
    terms["sup_total"] = terms["sup"] + cfg.w_nll * terms["sup_nll"]
    return terms


class SupervisedLoss(nn.Module):
    """Module wrapper of :func:`supervised_terms` returning ``sup_total``."""

    def __init__(self, cfg: SupervisedConfig = SupervisedConfig()):
        super().__init__()
        self.cfg = cfg

    def forward(self, outputs: dict[str, tuple[Tensor, Tensor]], gt: Tensor,
                scales: dict[str, Tensor] | None = None) -> Tensor:
        return supervised_terms(outputs, gt, scales, self.cfg)["sup_total"]


def add_supervised(terms: dict[str, Tensor], outputs: dict[str, tuple[Tensor, Tensor]],
                   gt: Tensor, scales: dict[str, Tensor] | None, w_supervised: float,
                   cfg: SupervisedConfig) -> dict[str, Tensor]:
    """``terms`` (a multiscopic_loss result) with the supervised terms joined and
    ``w_supervised · sup_total`` added to "total" (a new dict)."""
    sup = supervised_terms(outputs, gt, scales, cfg)
    out = {**terms, **sup}
    out["total"] = terms["total"] + w_supervised * sup["sup_total"]
    return out
