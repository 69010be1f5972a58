"""The supervised loss of synthetic pretraining (online/supervised.py) and its wiring into the
trainer (a batch's "gt" with LossConfig.w_supervised)."""

from __future__ import annotations

import math

import pytest
import torch

from online.multiscopic import LossConfig
from online.supervised import (
    SupervisedConfig,
    SupervisedLoss,
    gt_valid,
    laplacian_nll,
    smooth_l1_disparity,
    supervised_terms,
)
from online.trainer import TrainConfig, Trainer


def maps(seed: int = 0, shape=(2, 1, 8, 12), dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    gt = torch.rand(shape, generator=g, dtype=dtype) * 20 + 1
    disp = gt + torch.randn(shape, generator=g, dtype=dtype) * 2
    log_sigma = torch.randn(shape, generator=g, dtype=dtype) * 0.5
    return disp, log_sigma, gt


def test_perfect_prediction_gives_zero_disparity_loss():
    _, _, gt = maps()
    assert smooth_l1_disparity(gt.clone(), gt).item() == 0.0


def test_smooth_l1_known_values():
    gt = torch.full((1, 1, 1, 2), 10.0)
    disp = torch.tensor([[[[10.5, 13.0]]]])
    # β = 1: 0.5·0.5² = 0.125 inside the zone, |3| − 0.5 = 2.5 outside; mean 1.3125
    assert smooth_l1_disparity(disp, gt, beta=1.0).item() == pytest.approx(1.3125)
    # β = 0: plain L1
    assert smooth_l1_disparity(disp, gt, beta=0.0).item() == pytest.approx(1.75)


def test_laplacian_nll_known_value_and_minimum():
    gt = torch.full((1, 1, 1, 1), 5.0)
    disp = torch.full((1, 1, 1, 1), 7.0)
    s = torch.zeros(1, 1, 1, 1)
    assert laplacian_nll(disp, s, gt).item() == pytest.approx(2.0)  # 2·e⁰ + 0
    # the minimum over s is at σ = |err|: 1 + log 2
    s_opt = torch.full((1, 1, 1, 1), math.log(2.0))
    assert laplacian_nll(disp, s_opt, gt).item() == pytest.approx(1 + math.log(2.0))
    for ds in (-0.3, 0.3):
        assert laplacian_nll(disp, s_opt + ds, gt).item() > 1 + math.log(2.0)
    # offset: σ_px = e^offset · σ_net, so s_net = log 2 − 1 is the optimum with offset 1
    assert laplacian_nll(disp, s_opt - 1.0, gt, offset=1.0).item() == pytest.approx(
        1 + math.log(2.0))


def test_masking_ignores_unknown_ground_truth():
    disp, s, gt = maps()
    bad = gt.clone()
    bad[:, :, :4] = 0.0  # unknown (KITTI convention)
    bad[0, 0, 5, 5] = float("nan")
    keep = gt_valid(bad)
    assert int(keep.sum()) == gt.numel() - 2 * 4 * 12 - 1
    wild = disp.clone()
    wild[~keep] = 1e6  # whatever the net says there must not count
    assert smooth_l1_disparity(wild, bad).item() == pytest.approx(
        smooth_l1_disparity(disp, bad).item())
    assert torch.isfinite(laplacian_nll(wild, s, bad))
    # max_disp drops ground truth beyond the net's range
    assert int(gt_valid(gt, max_disp=10.0).sum()) == int((gt < 10).sum())


def test_no_valid_pixel_is_zero_with_a_gradient():
    disp = torch.ones(1, 1, 4, 4, requires_grad=True)
    loss = smooth_l1_disparity(disp, torch.zeros(1, 1, 4, 4))
    loss.backward()
    assert loss.item() == 0.0 and torch.all(disp.grad == 0)


def test_gradcheck_float64():
    disp, s, gt = maps(1, (1, 1, 4, 5), torch.float64)
    disp.requires_grad_(True)
    s.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda d: smooth_l1_disparity(d, gt, beta=1.0), (disp,))
    assert torch.autograd.gradcheck(
        lambda d, ls: laplacian_nll(d, ls, gt, detach_disparity=False, offset=0.5), (disp, s))


def test_nll_detached_disparity_gets_no_gradient():
    disp, s, gt = maps()
    disp.requires_grad_(True)
    s.requires_grad_(True)
    laplacian_nll(disp, s, gt).backward()
    assert disp.grad is None and s.grad is not None and s.grad.abs().sum() > 0


def test_shape_errors_name_the_argument():
    disp, s, gt = maps()
    with pytest.raises(ValueError, match="gt: expected shape"):
        smooth_l1_disparity(disp, gt[:, :, :4])
    with pytest.raises(ValueError, match=r"disp: expected a \(B, 1, H, W\)"):
        smooth_l1_disparity(disp[:, 0], gt)
    with pytest.raises(ValueError, match="log_sigma"):
        laplacian_nll(disp, s.expand(2, 3, 8, 12), gt)


def test_terms_bring_each_view_to_reference_px():
    _, s, gt = maps()
    # a view at twice the baseline sees twice the disparity, with twice the σ
    outputs = {"right": (gt * 2.0, s + math.log(2.0)), "left": (gt.clone(), s.clone())}
    scales = {"right": torch.full((2,), 2.0), "left": torch.ones(2)}
    t = supervised_terms(outputs, gt, scales)
    assert t["sup"].item() == 0.0 and t["sup_epe"].item() == 0.0
    alone = supervised_terms({"left": (gt.clone(), s.clone())}, gt)
    assert t["sup_nll"].item() == pytest.approx(alone["sup_nll"].item(), rel=1e-5)
    cfg = SupervisedConfig(w_nll=0.25)
    full = supervised_terms(outputs, gt, scales, cfg)
    assert full["sup_total"].item() == pytest.approx(0.25 * full["sup_nll"].item(), rel=1e-6)
    assert SupervisedLoss(cfg)(outputs, gt, scales).item() == pytest.approx(
        full["sup_total"].item())


def _batch(h=32, w=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    img = torch.rand(1, 3, h, w, generator=g)
    # a fronto-parallel scene at 2 px: right view = centre shifted left by 2, left by +2
    right = torch.roll(img, -2, dims=-1)
    left = torch.roll(img, 2, dims=-1)
    return {"images": {"left": left, "center": img, "right": right},
            "scales": {"left": torch.ones(1), "right": torch.ones(1)},
            "gt": torch.full((1, 1, h, w), 2.0)}


def test_trainer_adds_the_supervised_term_only_when_asked():
    torch.manual_seed(0)
    cfg = TrainConfig(loss=LossConfig(w_supervised=2.0, pyramid=(2,)), cpu_bf16=False)
    tr = Trainer(cfg, device="cpu")
    batch = _batch()
    with_gt = tr._loss_terms(batch)
    assert {"sup", "sup_nll", "sup_epe"} <= set(with_gt)
    no_gt = tr._loss_terms({k: v for k, v in batch.items() if k != "gt"})
    assert "sup" not in no_gt
    assert with_gt["total"].item() == pytest.approx(
        no_gt["total"].item() + 2.0 * with_gt["sup_total"].item(), rel=1e-4)
    off = Trainer(TrainConfig(loss=LossConfig(pyramid=(2,)), cpu_bf16=False), device="cpu")
    assert "sup" not in off._loss_terms(batch)  # the default weight 0: the paper's loss


def test_config_rejects_negative_weights():
    from rig.errors import ConfigError

    with pytest.raises(ConfigError, match="w_supervised"):
        LossConfig(w_supervised=-1.0)
