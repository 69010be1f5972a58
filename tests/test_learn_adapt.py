"""Adaptation on a deployment set: held-back loss before/after, rollback, any scene count."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from capture.sim import SimConfig, SimRig
from online.adapt import AdaptConfig, ProxiedScene, adapt, sample_batch, split_holdout
from online.checkpoint import DEFAULT_WEIGHTS, load_checkpoint
from online.multiscopic import LossConfig
from online.proxy import ProxyConfig
from online.trainer import TrainConfig, Trainer


def _scenes(n: int) -> list[ProxiedScene]:
    rig = SimRig(SimConfig(width=128, height=64, focal_px=112.0, seed=5, relayout_every=1,
                           supersample=1))
    return [ProxiedScene.from_multiview(rig.capture(), f"s{i}", ProxyConfig(max_disp=16))
            for i in range(n)]


def _trainer(lr: float, max_disp: int | None = 16) -> Trainer:
    torch.manual_seed(0)
    cfg = TrainConfig(preset="small", max_disp=max_disp, lr=lr, batch=2, crop=(64, 128),
                      loss=LossConfig(w_proxy=0.5, full_res_from_step=0))
    return Trainer(cfg, device="cpu")


def test_batches_carry_aligned_proxies_and_mirror_left_right():
    s = _scenes(1)
    b = sample_batch(s, 8, (32, 64), np.random.default_rng(0))
    assert b["images"]["center"].shape == (8, 3, 32, 64)
    assert b["proxy"].shape == b["proxy_keep"].shape == (8, 1, 32, 64)
    # a mirrored sample's center is the scene's center flipped: both kinds occur in 8 draws
    c = torch.from_numpy(s[0].images["center"]).permute(2, 0, 1).float() / 255
    flips = 0
    for i in range(8):
        crop = b["images"]["center"][i]
        flips += not any(torch.equal(crop, c[:, y:y + 32, x:x + 64])
                         for y in range(33) for x in range(65))
    assert 0 < flips < 8


def test_one_scene_adapts_and_reports_its_held_back_loss():
    scenes = _scenes(1)
    assert split_holdout(scenes, 5) == (scenes, scenes)
    tr = _trainer(1e-3)
    rep = adapt(tr, scenes, AdaptConfig(steps=15, batch=2, crop=(64, 128)))
    assert rep.steps == 15 and len(rep.losses) == 15 and tr.step_count == 15
    assert rep.heldback_after < rep.heldback_before and not rep.rolled_back
    assert "kept" in rep.line()


def test_adaptation_that_hurts_is_rolled_back():
    scenes = _scenes(5)
    train, held = split_holdout(scenes, 5)
    assert len(train) == 4 and held == [scenes[4]]
    tr = _trainer(1e-3, max_disp=None)  # the shipped weights' max disparity
    # trained weights: a wrecked random-init net can match no worse than the random one did
    # (its outputs saturate at a flat map that may even warp better)
    load_checkpoint(DEFAULT_WEIGHTS, tr)
    adapt(tr, scenes, AdaptConfig(steps=10, crop=(64, 128)))
    good = {k: v.clone() for k, v in tr.net.state_dict().items()}
    for g in tr.optimizer.param_groups:
        g["lr"] = 5.0  # wrecks the weights
    rep = adapt(tr, scenes, AdaptConfig(steps=5, crop=(64, 128)))
    assert rep.rolled_back and rep.heldback_after > rep.heldback_before
    for k, v in tr.net.state_dict().items():
        assert torch.equal(v, good[k]), k
    assert "rolled back" in rep.line()


def test_batches_carry_the_hint_cropped_and_mirrored_with_the_proxy():
    from online.guide import GUIDE_PROXY

    rig = SimRig(SimConfig(width=128, height=64, focal_px=112.0, seed=5, supersample=1))
    s = ProxiedScene.from_multiview(rig.capture(), "s", ProxyConfig(max_disp=16),
                                    replace(GUIDE_PROXY, max_disp=16))
    assert s.hint_keep.mean() > s.keep.mean()  # the hint is the denser configuration
    s.hint, s.hint_keep = s.proxy + 100.0, s.keep.copy()  # tagged: hint = proxy + 100 px
    b = sample_batch([s], 8, (32, 64), np.random.default_rng(0))
    assert torch.equal(b["hint_keep"], b["proxy_keep"])
    assert torch.allclose(b["hint"], b["proxy"] + 100.0)  # same window, same mirroring
    assert "hint" not in sample_batch(_scenes(1), 2, (32, 64), np.random.default_rng(0))
