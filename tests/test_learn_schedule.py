"""Coarse-to-fine loss schedule and the σ-relative threshold of the mutual-supervision gate."""

from __future__ import annotations

import pytest
import torch

from online.losses import mutual_gate_fractions
from online.multiscopic import LossConfig, multiscopic_loss
from rig.errors import ConfigError


def test_full_resolution_joins_the_pyramid_at_its_step():
    cfg = LossConfig(pyramid=(8, 4, 2), full_res_from_step=100)
    assert cfg.levels(None) == (8, 4, 2)
    assert cfg.levels(99) == (8, 4, 2)
    assert cfg.levels(100) == (8, 4, 2, 1)
    assert LossConfig(full_res_from_step=None).levels(10**6) == (8, 4, 2)
    assert LossConfig(pyramid=(1,), full_res_from_step=0).levels(5) == (1,)


def test_loss_value_changes_when_the_full_resolution_level_joins():
    g = torch.Generator().manual_seed(0)
    images = {v: torch.rand(1, 3, 32, 64, generator=g) for v in ("left", "center", "right")}
    outputs = {v: (torch.rand(1, 1, 32, 64, generator=g) * 3, torch.zeros(1, 1, 32, 64))
               for v in ("left", "right")}
    cfg = LossConfig(full_res_from_step=10)
    early = multiscopic_loss(images, outputs, {}, cfg, step=9)["photo"]
    late = multiscopic_loss(images, outputs, {}, cfg, step=10)["photo"]
    coarse_only = multiscopic_loss(images, outputs, {}, LossConfig(full_res_from_step=None))
    assert early.item() == coarse_only["photo"].item()
    # random images match worst at full resolution: the mean over levels rises
    assert late.item() > early.item()


def test_gate_fractions_count_each_branch():
    a = torch.tensor([0.0, 0.0, 2.0, 2.0]).view(1, 1, 1, 4)
    b = torch.tensor([0.0, 2.0, 0.0, 2.0]).view(1, 1, 1, 4)
    f = mutual_gate_fractions(a, b, torch.e)  # log T = 1
    assert (f["both"].item(), f["one"].item(), f["none"].item()) == (0.25, 0.5, 0.25)


def test_percentile_threshold_splits_a_calibrated_head_that_a_fixed_e_does_not():
    # a head that learned σ well below e everywhere: the paper's fixed T_σ calls every pixel
    # confident, a percentile still separates the worst ones
    g = torch.Generator().manual_seed(1)
    images = {v: torch.rand(1, 3, 32, 32, generator=g) for v in ("left", "center", "right")}
    sa, sb = torch.rand(1, 1, 32, 32, generator=g) - 3, torch.rand(1, 1, 32, 32, generator=g) - 3
    outputs = {"right": (torch.ones(1, 1, 32, 32), sa), "left": (torch.ones(1, 1, 32, 32), sb)}
    fixed = multiscopic_loss(images, outputs, {}, LossConfig(pyramid=(1,), t_sigma_percentile=None))
    rel = multiscopic_loss(images, outputs, {}, LossConfig(pyramid=(1,), t_sigma_percentile=70.0))
    assert fixed["gate_both"].item() == 1.0
    # 30 % of the pooled pixels are above the threshold: both confident ≈ 0.7² … 0.7
    assert 0.4 < rel["gate_both"].item() < 0.7
    assert rel["gate_none"].item() > 0.0
    total = rel["gate_both"] + rel["gate_one"] + rel["gate_none"]
    assert total.item() == pytest.approx(1.0)


def test_schedule_config_errors():
    with pytest.raises(ConfigError, match="t_sigma_percentile"):
        LossConfig(t_sigma_percentile=100.0)
    with pytest.raises(ConfigError, match="w_proxy"):
        LossConfig(w_proxy=-1.0)
