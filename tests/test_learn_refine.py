"""Edge-aware residual refinement: identity at start, sub-pixel learning, full-resolution maps."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from online.network import MultiscopicNet, get_preset
from online.refine import Refinement, RefineStage, upsample2
from online.warp import sample_shifted


def _texture(h: int, w: int, seed: int = 0) -> torch.Tensor:
    """A smooth random texture (bicubic from 1/4 resolution): bilinear warps of it are
    accurate to far below the sub-pixel steps tested here."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(1, 3, h // 4, w // 4, generator=g)
    return F.interpolate(x, (h, w), mode="bicubic", align_corners=False).clamp(0, 1)


def test_untrained_refinement_is_bilinear_upsampling():
    torch.manual_seed(0)
    ref = Refinement((8, 8), (1, 2), 6.0)
    for st in ref.stages:
        torch.nn.init.zeros_(st.head.weight)
        torch.nn.init.zeros_(st.head.bias)
    d = torch.rand(1, 1, 8, 16) * 5
    s = torch.randn(1, 1, 8, 16)
    img = torch.rand(1, 3, 32, 64)
    out_d, out_s = ref(d, s, img, img)
    want_d, want_s = upsample2(*upsample2(d, s))
    torch.testing.assert_close(out_d, want_d.clamp_min(0))
    torch.testing.assert_close(out_s, want_s)
    assert out_d.shape == (1, 1, 32, 64)


def test_a_stage_learns_the_sub_pixel_residual_from_the_images():
    # right = center shifted by a sub-pixel 3.4 px; the coarse estimate is the rounded 3 px:
    # trained on the photometric error alone, the stage recovers the fraction
    torch.manual_seed(0)
    true = 3.4
    center = _texture(24, 64)
    right = sample_shifted(center, torch.full((1, 1, 24, 64), true))  # I_c(u) = I_r(u − D)
    stage = RefineStage(16, (1, 2), 6.0)
    opt = torch.optim.Adam(stage.parameters(), lr=3e-3)
    coarse = torch.full((1, 1, 24, 64), 3.0)
    s0 = torch.zeros_like(coarse)
    inner = (..., slice(4, -4), slice(8, -8))  # away from the borders the warp clamps

    def err() -> float:
        with torch.no_grad():
            d, _ = stage(coarse, s0, center, right)
        return (d[inner] - true).abs().mean().item()

    before = err()
    for _ in range(150):
        d, _ = stage(coarse, s0, center, right)
        loss = (sample_shifted(right, -d) - center)[inner].abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = err()
    assert before > 0.35
    assert after < 0.12, (before, after)


def test_small_preset_predicts_full_resolution_maps_with_refinement():
    p = get_preset("small")
    assert p.refine and p.hourglass_up == "trilinear"
    net = MultiscopicNet(p).eval()
    c = torch.rand(1, 3, 64, 128)
    with torch.no_grad():
        d, s = net(c, c)
    assert d.shape == s.shape == (1, 1, 64, 128)
    assert (d >= 0).all() and (s.abs() <= 6.0).all()


def test_refine_only_training_leaves_the_coarse_part_and_its_statistics_alone():
    import pytest

    from online.trainer import TrainConfig, Trainer
    from rig.errors import ConfigError

    torch.manual_seed(0)
    t = Trainer(TrainConfig(preset="small", max_disp=16, batch=1, crop=(32, 64),
                            trainable="refine"), device="cpu")
    before = {k: v.clone() for k, v in t.net.state_dict().items()}
    c = _texture(32, 64)
    r = sample_shifted(c, torch.full((1, 1, 32, 64), 2.0))
    for _ in range(3):
        assert t.step({"images": {"center": c, "right": r},
                       "scales": {"right": torch.ones(1)}})["skipped"] == 0.0
    after = t.net.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("refinement.") for k in changed), sorted(changed)[:5]
    # BatchNorm running statistics are buffers, not parameters: they must not move either
    assert not any("running_mean" in k for k in changed)
    with pytest.raises(ConfigError, match="no such stages"):
        Trainer(TrainConfig(preset="paper", trainable="refine"), device="cpu")
