"""The combined loss: ablation switches, cross warps, baseline scaling, weights."""

from __future__ import annotations

import math

import pytest
import torch

from online.losses import photometric_loss
from online.multiscopic import LossConfig, loss_views, multiscopic_loss
from online.warp import warp_to_center
from rig.errors import ConfigError

H, W, D = 24, 40, 3.0


def _rig(scale_left: float = 1.0, seed: int = 0):
    """Textured center and side views shifted by the rig convention, D px (reference)."""
    g = torch.Generator().manual_seed(seed)
    # smooth-ish texture: upsampled noise, so that sub-pixel errors change SSIM
    tex = torch.nn.functional.interpolate(torch.rand(1, 3, H // 2, W // 2 + 8, generator=g),
                                          (H, W + 16), mode="bilinear", align_corners=False)
    c = tex[..., 8:8 + W]
    sl = int(D * scale_left)
    images = {
        "center": c,
        "right": tex[..., 8 + int(D):8 + int(D) + W],  # I_r(x) = T(x + 8 + D): I_c(u) = I_r(u − D)
        "left": tex[..., 8 - sl:8 - sl + W],  # I_l(x) = T(x + 8 − D·s_l)
    }
    scales = {"right": torch.tensor([1.0]), "left": torch.tensor([scale_left])}
    return images, scales


def _out(d, s=0.0):
    return (torch.full((1, 1, H, W), float(d)), torch.full((1, 1, H, W), float(s)))


@pytest.mark.parametrize("mode", ["2-images", "3-no-cross", "cross", "cross+mutual", "full"])
def test_true_disparity_beats_wrong_one_in_every_mode(mode):
    images, scales = _rig()
    cfg = LossConfig(mode=mode, pyramid=(1,))
    good = multiscopic_loss(images, {"right": _out(D), "left": _out(D)}, scales, cfg)
    bad = multiscopic_loss(images, {"right": _out(D + 1.5), "left": _out(D + 1.5)}, scales, cfg)
    assert good["photo"] < 0.04 < 0.1 < bad["photo"]
    assert good["total"] < bad["total"]


def test_ablation_switches_select_terms():
    images, scales = _rig()
    outputs = {"right": _out(D), "left": _out(D + 2)}  # the left estimate is wrong
    terms = {m: multiscopic_loss(images, outputs, scales, LossConfig(mode=m, pyramid=(1,)))
             for m in ("2-images", "3-no-cross", "cross", "cross+mutual", "full")}
    # 2 images: only the right pair (correct) → the wrong left estimate is invisible
    assert terms["2-images"]["photo"] < 0.04
    assert terms["2-images"]["smooth"] == 0.0 and terms["2-images"]["mutual"] == 0.0
    # no cross: I_cl^l and I_cr^r (one wrong of two); cross: also I_cl^r (right) and I_cr^l
    # (wrong): two wrong of four → the same mean here, but each path is a different image
    assert terms["3-no-cross"]["photo"] > 0.1
    assert terms["cross"]["photo"] > 0.1
    for m in ("2-images", "3-no-cross", "cross", "cross+mutual"):
        assert terms[m]["unc"] == 0.0
    assert terms["cross"]["mutual"] == 0.0
    assert terms["cross+mutual"]["mutual"].item() == pytest.approx(2.0)
    assert terms["full"]["mutual"].item() == pytest.approx(2.0)  # both confident (s = 0)
    assert terms["full"]["unc"] != 0.0


def test_photo_is_the_mean_over_the_papers_warps():
    # I_cl^l = I_l(u + D_l), I_cl^r = I_l(u + D_r), I_cr^r = I_r(u − D_r), I_cr^l = I_r(u − D_l)
    images, scales = _rig()
    dr, dl = _out(D)[0], _out(D + 2)[0]
    outputs = {"right": (dr, dr * 0), "left": (dl, dl * 0)}
    c = images["center"]
    p = {
        "cl^l": photometric_loss(warp_to_center(images["left"], dl, "left"), c),
        "cl^r": photometric_loss(warp_to_center(images["left"], dr, "left"), c),
        "cr^r": photometric_loss(warp_to_center(images["right"], dr, "right"), c),
        "cr^l": photometric_loss(warp_to_center(images["right"], dl, "right"), c),
    }
    cross = multiscopic_loss(images, outputs, scales, LossConfig(mode="cross", pyramid=(1,)))["photo"]
    assert cross.item() == pytest.approx(sum(p.values()).item() / 4, rel=1e-6)
    no_cross = multiscopic_loss(images, outputs, scales, LossConfig(mode="3-no-cross", pyramid=(1,)))["photo"]
    assert no_cross.item() == pytest.approx((p["cl^l"] + p["cr^r"]).item() / 2, rel=1e-6)
    two = multiscopic_loss(images, outputs, scales, LossConfig(mode="2-images", pyramid=(1,)))["photo"]
    assert two.item() == pytest.approx(p["cr^r"].item(), rel=1e-6)


def test_unequal_baselines_scale_disparity():
    images, scales = _rig(scale_left=2.0)
    # outputs are in each pair's own px: the left pair sees 2·D
    outputs = {"right": _out(D), "left": _out(2 * D)}
    ok = multiscopic_loss(images, outputs, scales, LossConfig(mode="full", pyramid=(1,)))
    assert ok["photo"] < 0.06
    assert ok["mutual"].item() == pytest.approx(0.0, abs=1e-6)
    ignored = {"right": torch.tensor([1.0]), "left": torch.tensor([1.0])}
    wrong = multiscopic_loss(images, outputs, ignored, LossConfig(mode="full", pyramid=(1,)))
    assert wrong["photo"] > 0.1 and wrong["mutual"].item() == pytest.approx(D)


def test_total_is_the_weighted_sum_and_gradients_flow():
    images, scales = _rig()
    d = torch.full((1, 1, H, W), D + 0.7, requires_grad=True)
    s = torch.zeros(1, 1, H, W, requires_grad=True)
    cfg = LossConfig(mode="full", w_photo=1.0, w_unc=0.5, w_mutual=0.25, w_smooth=0.125, pyramid=(1,))
    t = multiscopic_loss(images, {"right": (d, s), "left": (d * 1.1, s)}, scales, cfg)
    want = t["photo"] + 0.5 * t["unc"] + 0.25 * t["mutual"] + 0.125 * t["smooth"]
    assert t["total"].item() == pytest.approx(want.item())
    t["total"].backward()
    assert d.grad.abs().sum() > 0 and s.grad.abs().sum() > 0


def test_uncertain_view_is_supervised_by_the_confident_one():
    images, scales = _rig()
    dl = torch.full((1, 1, H, W), D + 2, requires_grad=True)
    dr = torch.full((1, 1, H, W), D, requires_grad=True)
    unc = torch.full((1, 1, H, W), 1.5)  # σ > e: uncertain
    conf = torch.zeros(1, 1, H, W)
    t = multiscopic_loss(images, {"right": (dr, conf), "left": (dl, unc)}, scales,
                         LossConfig(mode="full", w_photo=0, w_unc=0, w_smooth=0, pyramid=(1,),
                                    t_sigma_percentile=None))  # the paper's T_σ = e
    t["total"].backward()
    assert dr.grad is None or dr.grad.abs().sum() == 0  # the confident map is a label
    assert dl.grad.abs().sum() > 0


def test_config_and_input_errors():
    with pytest.raises(ConfigError, match="expected one of"):
        LossConfig(mode="stereo")
    with pytest.raises(ConfigError, match="t_sigma"):
        LossConfig(t_sigma=0)
    assert LossConfig().t_sigma == pytest.approx(math.e)
    assert loss_views(["left", "right"], "2-images") == ["right"]
    assert loss_views(["left", "top", "right"], "full") == ["right", "left", "top"]
    images, scales = _rig()
    with pytest.raises(ValueError, match="expected a 'center' view"):
        multiscopic_loss({"right": images["right"]}, {"right": _out(D)}, scales, LossConfig())
    with pytest.raises(ValueError, match="expected view 'bottom'"):
        multiscopic_loss(images, {"bottom": _out(D)}, scales, LossConfig())


def test_pyramid_levels_average_the_formula_on_pooled_inputs():
    import torch.nn.functional as F

    images, scales = _rig()
    outputs = {"right": _out(D), "left": _out(D + 0.5)}
    one = LossConfig(mode="full", pyramid=(1,))
    p2 = multiscopic_loss(images, outputs, scales, LossConfig(mode="full", pyramid=(2,)))
    pooled_im = {k: F.avg_pool2d(v, 2) for k, v in images.items()}
    pooled_out = {k: (F.avg_pool2d(d, 2) / 2, F.avg_pool2d(s, 2)) for k, (d, s) in outputs.items()}
    by_hand = multiscopic_loss(pooled_im, pooled_out, scales, one)
    for k in by_hand:
        assert p2[k] == pytest.approx(float(by_hand[k]), rel=1e-5), k
    both = multiscopic_loss(images, outputs, scales, LossConfig(mode="full", pyramid=(1, 2)))
    full = multiscopic_loss(images, outputs, scales, one)
    assert both["total"] == pytest.approx(float(full["total"] + p2["total"]) / 2, rel=1e-5)
    # the default pyramid still ranks the true disparity far above a wrong one
    good = multiscopic_loss(images, {"right": _out(D), "left": _out(D)}, scales, LossConfig())
    bad = multiscopic_loss(images, {"right": _out(D + 3.0), "left": _out(D + 3.0)}, scales, LossConfig())
    assert 2 * good["photo"] < bad["photo"]
    with pytest.raises(ConfigError, match="pyramid"):
        LossConfig(pyramid=(0,))
    with pytest.raises(ValueError, match="too small"):
        multiscopic_loss(images, outputs, scales, LossConfig(pyramid=(1000,)))


def test_a_pyramid_pooled_level_from_level_equals_each_level_pooled_from_full_size():
    """The pyramid pools 2 → 4 → 8 (each level from the finest that divides it): the same
    terms, to float rounding, as pooling the full-size maps by each factor, also where the
    size is not divisible (the floor crop covers the same pixels)."""
    import torch.nn.functional as F

    from online.multiscopic import _loss_at_level

    g = torch.Generator().manual_seed(4)
    h, w = 70, 90
    images = {v: torch.rand(1, 3, h, w, generator=g) for v in ("center", "left", "right")}
    outputs = {v: (2.0 + torch.rand(1, 1, h, w, generator=g), 0.3 * torch.randn(1, 1, h, w,
                                                                                 generator=g))
               for v in ("left", "right")}
    scales = {"left": torch.tensor([1.0]), "right": torch.tensor([1.0])}
    cfg = LossConfig(mode="full", pyramid=(8, 4, 2), full_res_from_step=0)
    got = multiscopic_loss(images, outputs, scales, cfg, step=0)
    per_level = []
    for p in (8, 4, 2, 1):
        im = {k: F.avg_pool2d(v, p) for k, v in images.items()}
        out = {k: (F.avg_pool2d(d, p) / p, F.avg_pool2d(s_, p)) for k, (d, s_) in outputs.items()}
        per_level.append(_loss_at_level(im, out, scales, cfg))
    for k in ("total", "photo", "unc", "mutual", "smooth"):
        want = torch.stack([lv[k] for lv in per_level]).mean()
        assert float(got[k]) == pytest.approx(float(want), rel=1e-5), k


def test_quantile_rows_is_torch_quantile_by_selection():
    from online.multiscopic import quantile_rows

    torch.manual_seed(0)
    for n in (1, 2, 7, 1000):
        x = torch.randn(3, n)
        for q in (0.0, 0.3, 0.7, 0.999, 1.0):
            # to float32 rounding of the interpolation weight (torch computes it in the
            # tensor's dtype): far below the 1e-4 margin the threshold adds
            torch.testing.assert_close(quantile_rows(x, q), torch.quantile(x, q, dim=1),
                                       atol=1e-4, rtol=0)
