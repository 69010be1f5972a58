"""The loss terms: known values, known shifts, gradients, shapes, module == function."""

from __future__ import annotations

import math

import pytest
import torch

from online.losses import (
    MutualLoss,
    SmoothnessLoss,
    SSIMLoss,
    UncertainL1Loss,
    mutual_loss,
    photometric_loss,
    smoothness_loss,
    ssim,
    uncertain_l1_loss,
)
from online.warp import warp_to_center


def _img(seed=0, shape=(2, 3, 12, 16), dtype=torch.float32):
    return torch.rand(*shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)


# -- SSIM / photometric ------------------------------------------------------------------------


def test_ssim_identical_is_one_and_loss_zero():
    x = _img()
    torch.testing.assert_close(ssim(x, x), torch.ones_like(x))
    assert photometric_loss(x, x).item() == pytest.approx(0.0, abs=1e-6)


def test_ssim_matches_direct_formula_at_an_interior_pixel():
    x, y = _img(1, (1, 1, 9, 9), torch.float64), _img(2, (1, 1, 9, 9), torch.float64)
    px, py = x[0, 0, 2:7, 2:7], y[0, 0, 2:7, 2:7]  # the 5×5 window around (4, 4)
    mx, my = px.mean(), py.mean()
    vx, vy = (px * px).mean() - mx**2, (py * py).mean() - my**2
    cxy = (px * py).mean() - mx * my
    c1, c2 = 0.01**2, 0.03**2
    want = (2 * mx * my + c1) * (2 * cxy + c2) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
    assert ssim(x, y)[0, 0, 4, 4].item() == pytest.approx(want.item(), rel=1e-9)


def test_photometric_loss_finds_the_true_shift():
    g = torch.Generator().manual_seed(3)
    center = torch.rand(1, 3, 16, 32, generator=g)
    right = torch.roll(center, -4, dims=-1)  # I_c(u) = I_r(u − 4)
    losses = [photometric_loss(warp_to_center(right, torch.full((1, 1, 16, 32), float(d)),
                                              "right")[..., 4:28], center[..., 4:28]).item()
              for d in range(8)]
    assert min(range(8), key=losses.__getitem__) == 4
    assert losses[4] < 1e-6 < losses[3]


def test_photometric_mask_and_range():
    x, y = _img(0), _img(1)
    loss = photometric_loss(x, y)
    assert 0.0 < loss.item() <= 1.0
    mask = torch.zeros(2, 1, 12, 16, dtype=torch.bool)
    mask[..., :6, :] = True
    full = ((1 - ssim(x, y)) / 2).clamp(0, 1)
    assert photometric_loss(x, y, mask=mask).item() == pytest.approx(full[..., :6, :].mean().item(), rel=1e-5)


def test_photometric_gradcheck():
    x = _img(0, (1, 1, 6, 7), torch.float64).requires_grad_()
    y = _img(1, (1, 1, 6, 7), torch.float64)
    assert torch.autograd.gradcheck(lambda a: photometric_loss(a, y), (x,))


# -- uncertainty-aware L1 ------------------------------------------------------------------------


def test_uncertain_l1_known_values():
    x = _img()
    s = torch.zeros(2, 1, 12, 16)
    assert uncertain_l1_loss(x, x, s).item() == pytest.approx(0.0, abs=1e-7)
    # |d| = 0.1 everywhere, s = log σ = 0.5 → √2 e^-0.5 · 0.1 + 0.5
    y = x + 0.1
    want = math.sqrt(2) * math.exp(-0.5) * 0.1 + 0.5
    assert uncertain_l1_loss(y, x, s + 0.5).item() == pytest.approx(want, rel=1e-5)


def test_uncertain_l1_optimal_sigma_is_sqrt2_residual():
    # d/ds (√2 e^-s r + s) = 0 at σ = e^s = √2 r: the head learns σ from the residual
    x = _img(0, (1, 3, 1, 1), torch.float64)
    y = x + 0.2
    s = torch.zeros(1, 1, 1, 1, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.SGD([s], lr=0.2)
    for _ in range(400):
        opt.zero_grad()
        uncertain_l1_loss(y, x, s).backward()
        opt.step()
    assert s.mean().item() == pytest.approx(math.log(math.sqrt(2) * 0.2), abs=1e-3)


def test_uncertain_l1_gradcheck():
    x = _img(0, (1, 2, 4, 5), torch.float64).requires_grad_()
    y = _img(1, (1, 2, 4, 5), torch.float64)
    s = (torch.rand(1, 1, 4, 5, dtype=torch.float64) - 0.5).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b: uncertain_l1_loss(a, y, b), (x, s))


# -- mutual supervision ------------------------------------------------------------------------


def _maps():
    da = torch.tensor([[[[1.0, 2.0, 3.0, 4.0]]]], requires_grad=True)
    db = torch.tensor([[[[1.5, 2.5, 5.0, 0.0]]]], requires_grad=True)
    # pixel 0: both confident, 1: a uncertain, 2: b uncertain, 3: both uncertain
    sa = torch.tensor([[[[0.0, 1.5, 0.0, 2.0]]]])
    sb = torch.tensor([[[[0.0, 0.0, 1.0, 2.0]]]])  # s = 1 is σ = e = T_σ → uncertain
    return da, sa, db, sb


def test_mutual_cases_and_stop_gradient():
    da, sa, db, sb = _maps()
    loss = mutual_loss(da, sa, db, sb)
    assert loss.item() == pytest.approx((0.5 + 0.5 + 2.0 + 0.0) / 4)
    loss.backward()
    # pixel 0 both learn; 1 only a learns (b is a label); 2 only b learns; 3 nobody
    assert da.grad[0, 0, 0].tolist() == [-0.25, -0.25, 0.0, 0.0]
    assert db.grad[0, 0, 0].tolist() == [0.25, 0.0, 0.25, 0.0]


def test_mutual_without_uncertainty_is_plain_l1():
    da, sa, db, sb = _maps()
    assert mutual_loss(da, sa, db, sb, uncertainty_aware=False).item() == pytest.approx(
        (0.5 + 0.5 + 2.0 + 4.0) / 4)


def test_mutual_identical_is_zero_and_gradcheck():
    d = torch.rand(1, 1, 4, 4, dtype=torch.float64) * 5
    s = torch.zeros(1, 1, 4, 4, dtype=torch.float64)
    assert mutual_loss(d, s, d.clone(), s).item() == 0.0
    a = d.clone().requires_grad_()
    b = (d + 0.3 + torch.rand_like(d)).requires_grad_()
    assert torch.autograd.gradcheck(lambda x, y: mutual_loss(x, s, y, s), (a, b))


# -- smoothness --------------------------------------------------------------------------------


def test_smoothness_constant_disparity_is_zero():
    img = _img()
    assert smoothness_loss(torch.full((2, 1, 12, 16), 7.0), img).item() == 0.0


def test_smoothness_known_value_with_discontinuity_penalty():
    img = torch.zeros(1, 3, 2, 3)  # flat image: edge weights 1
    disp = torch.tensor([[[[0.0, 0.2, 1.2], [0.0, 0.2, 1.2]]]])
    # x steps: 0.2 and 1.0 (+K) per row → mean (0.2 + 11.0) / 2; y steps 0
    assert smoothness_loss(disp, img).item() == pytest.approx((0.2 + 11.0) / 2)
    # an image edge where the disparity jumps lowers the weight by e^(−γ·|∂I|)
    img[..., 2] = 0.5
    assert smoothness_loss(disp, img).item() == pytest.approx((0.2 + 11.0 * math.exp(-5)) / 2,
                                                              rel=1e-5)


def test_smoothness_gradcheck():
    img = _img(0, (1, 3, 4, 5), torch.float64)
    d = (torch.rand(1, 1, 4, 5, dtype=torch.float64) * 0.3).requires_grad_()  # steps < 0.5
    assert torch.autograd.gradcheck(lambda x: smoothness_loss(x, img), (d,))


# -- shapes and modules ------------------------------------------------------------------------


def test_shape_errors_say_expected_and_got():
    x = _img()
    with pytest.raises(ValueError, match=r"target: expected the shape of warped .* got"):
        photometric_loss(x, x[..., :8])
    with pytest.raises(ValueError, match=r"log_sigma: expected \(B, 1, H, W\), got \(2, 3, 12, 16\)"):
        uncertain_l1_loss(x, x, torch.zeros(2, 3, 12, 16))
    with pytest.raises(ValueError, match=r"disp_b: expected"):
        mutual_loss(torch.zeros(1, 1, 4, 4), torch.zeros(1, 1, 4, 4), torch.zeros(1, 1, 4, 5),
                    torch.zeros(1, 1, 4, 5))
    with pytest.raises(ValueError, match=r"disp: expected"):
        smoothness_loss(torch.zeros(2, 2, 12, 16), x)
    with pytest.raises(TypeError, match="expected a torch.Tensor"):
        photometric_loss(x.numpy(), x)
    with pytest.raises(ValueError, match="window: expected an odd"):
        ssim(x, x, window=4)


def test_modules_equal_functions():
    x, y = _img(0), _img(1)
    s = torch.rand(2, 1, 12, 16) - 0.5
    d1, d2 = torch.rand(2, 1, 12, 16) * 4, torch.rand(2, 1, 12, 16) * 4
    assert SSIMLoss()(x, y).item() == photometric_loss(x, y).item()
    assert UncertainL1Loss()(x, y, s).item() == uncertain_l1_loss(x, y, s).item()
    assert MutualLoss(t_sigma=1.2)(d1, s, d2, -s).item() == mutual_loss(d1, s, d2, -s, 1.2).item()
    assert SmoothnessLoss(k=3, gamma=5)(d1, x).item() == smoothness_loss(d1, x, k=3, gamma=5).item()


def test_ssim_of_stacked_warps_against_one_target_is_each_warps_ssim():
    # k warps of one target in one call (the multiscopic loss's P pairs): block i of the
    # result is SSIM(warp i, target); a batch that does not divide is an error
    torch.manual_seed(0)
    target = torch.rand(2, 3, 16, 20)
    warps = [torch.rand(2, 3, 16, 20) for _ in range(3)]
    together = ssim(torch.cat(warps, 0), target)
    for i, w in enumerate(warps):
        torch.testing.assert_close(together[2 * i: 2 * i + 2], ssim(w, target))
    with pytest.raises(ValueError, match="y: expected the shape of x"):
        ssim(torch.rand(3, 3, 16, 20), target)


@pytest.mark.parametrize("k", [1, 3])
def test_ssim_closed_form_gradient_is_autograds(k):
    # against a target that takes no gradient (the loss's images) ssim's backward is a closed
    # form (online/losses.py _SSIMTargetFixed): it matches finite differences (gradcheck) and
    # autograd through the same arithmetic (the path a target with a gradient takes), at the
    # borders (reflection padding folded back) as inside
    x = _img(4, (k, 2, 7, 9), torch.float64).requires_grad_()
    y = _img(5, (1, 2, 7, 9), torch.float64)
    assert torch.autograd.gradcheck(lambda t: ssim(t, y), (x,))
    g = torch.randn(k, 2, 7, 9, dtype=torch.float64, generator=torch.Generator().manual_seed(6))
    closed = torch.autograd.grad(ssim(x, y), x, g)[0]
    yg = y.clone().requires_grad_()
    with torch.no_grad():  # the plain path an evaluation takes
        plain = ssim(x, y)
    torch.testing.assert_close(ssim(x, y), plain, rtol=1e-12, atol=1e-12)
    auto = torch.autograd.grad(ssim(x, yg), x, g)[0]
    torch.testing.assert_close(closed, auto, rtol=1e-10, atol=1e-12)
    assert closed[..., 0, :].abs().sum() > 0  # the border rows take a gradient
