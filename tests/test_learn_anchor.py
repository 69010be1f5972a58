"""The start-weights anchor (online/anchor.py): in the proxy's holes a fine-tuning run on a stereo
pair stays near the weights it started from, where the labels are it learns as before; a
batch with a view on each side is not anchored."""

from __future__ import annotations

import math

import pytest
import torch

from online.anchor import anchor_loss
from online.multiscopic import LossConfig
from online.trainer import TrainConfig, Trainer
from rig.errors import ConfigError

torch.set_num_threads(1)


def _batch(b=2, h=32, w=64, seed=0, d=4, label=6.0, views=("right",)):
    """A textured plane at ``d`` px seen by the center and ``views``, with a proxy that keeps
    the left half of every row at ``label`` px (a wrong label on purpose: the net must move
    there) and nothing on the right."""
    g = torch.Generator().manual_seed(seed)
    tex = torch.rand(b, 3, h, w + 2 * d, generator=g)
    crops = {"center": tex[..., d:d + w], "right": tex[..., 2 * d:2 * d + w], "left": tex[..., :w]}
    images = {v: crops[v] for v in ("center", *views)}
    keep = torch.zeros(b, 1, h, w, dtype=torch.bool)
    keep[..., : w // 2] = True
    return {"images": images, "scales": {v: torch.ones(b) for v in views},
            "proxy": torch.where(keep, label, 0.0), "proxy_keep": keep}


def _trainer(w_anchor: float, multiscopic: bool = False, **kw) -> Trainer:
    torch.manual_seed(0)
    loss = LossConfig(w_proxy=1.0, w_anchor=w_anchor, anchor_multiscopic=multiscopic)
    return Trainer(TrainConfig(max_disp=16, lr=2e-3, loss=loss, freeze_bn=True, cpu_bf16=False,
                               **kw), device="cpu")


def test_anchor_loss_counts_the_holes_only_in_reference_px():
    ones = torch.ones(1, 1, 4, 6)
    holes = torch.zeros(1, 1, 4, 6, dtype=torch.bool)
    holes[..., 3:] = True
    # the right view's baseline is twice the reference: its maps are in px of twice the size
    start = {"right": (4.0 * ones, ones), "left": (2.0 * ones, ones)}
    net = {"right": (4.0 * ones, ones), "left": (2.0 * ones, ones)}
    net["right"][0][..., :3] = 40.0  # off by far, but where the proxy has labels: not anchored
    net["left"][0][..., 3:] = 3.0  # 1 reference px off in the holes
    scales = {"right": torch.tensor([2.0]), "left": torch.tensor([1.0])}
    got = anchor_loss(net, start, scales, holes, ["right", "left"])
    eps = 0.1
    assert float(got) == pytest.approx((math.sqrt(1 + eps * eps) - eps) / 2, rel=1e-5)
    net["right"][0][..., 3:] = 6.0  # 2 px of the right pair = 1 reference px
    got = anchor_loss(net, start, scales, holes, ["right", "left"])
    assert float(got) == pytest.approx(math.sqrt(1 + eps * eps) - eps, rel=1e-5)
    with pytest.raises(ValueError, match="views"):
        anchor_loss(net, {"right": start["right"]}, scales, holes, ["right", "left"])


def test_anchor_starts_at_zero_and_stays_out_of_the_guards_loss():
    t = _trainer(w_anchor=1.0)
    out = t.step(_batch())
    # the first step's anchor is the net itself (BatchNorm frozen: the same forward)
    assert out["anchor"] < 1e-5 and t.anchor_net is not None
    for s in range(1, 4):
        out = t.step(_batch(seed=s))
    assert out["anchor"] > 1e-3  # the net moved away from its start
    # the collapse guard watches the self-supervised loss, not the distance to the start
    plain = _trainer(w_anchor=0.0)
    plain.net.load_state_dict(t.net.state_dict())
    assert t.evaluate_loss(_batch()) == pytest.approx(plain.evaluate_loss(_batch()), rel=1e-6)
    assert plain.step(_batch()).get("anchor") is None and plain.anchor_net is None


def _flat_right(batch: dict) -> dict:
    """The right half of every view without texture (the proxy's holes there): the case of
    docs/RESULTS.md §0j, where the photometric term cannot say where the surface is."""
    for x in batch["images"].values():
        x[..., x.shape[-1] // 2:] = 0.5
    return batch


def test_anchor_holds_the_holes_to_the_start_while_the_labels_teach():
    batches = [_flat_right(_batch(seed=s)) for s in range(16)]
    probe = _flat_right(_batch(seed=99))
    keep = probe["proxy_keep"]
    runs = {}
    for w in (0.0, 1.0):
        t = _trainer(w_anchor=w)
        d0 = t.predict(probe["images"])["right"][0]
        for b in batches:
            assert t.step(b)["skipped"] == 0.0
        d1 = t.predict(probe["images"])["right"][0]
        runs[w] = {"hole_drift": float((d1 - d0).abs()[~keep].mean()),
                   "label_err_before": float((d0 - 6.0).abs()[keep].mean()),
                   "label_err_after": float((d1 - 6.0).abs()[keep].mean())}
    free, held = runs[0.0], runs[1.0]
    # without the anchor the textureless half follows wherever the labels pull the net
    assert free["hole_drift"] > 1.0, runs
    assert held["hole_drift"] < 0.5 * free["hole_drift"], runs
    # where the proxy has labels the anchored run still learns them
    assert held["label_err_after"] < 0.3 * held["label_err_before"], runs


def test_a_batch_with_both_side_views_is_not_anchored_unless_asked():
    three = ("left", "right")
    t = _trainer(w_anchor=1.0)
    outs = [t.step(_flat_right(_batch(seed=s, views=three))) for s in range(3)]
    assert all("anchor" not in o for o in outs) and t.step_count == 3
    # a pair's batch in the same run is anchored to the same start (the run's first step)
    assert t.step(_flat_right(_batch(seed=7)))["anchor"] > 1e-3
    t = _trainer(w_anchor=1.0, multiscopic=True)
    outs = [t.step(_flat_right(_batch(seed=s, views=three))) for s in range(3)]
    assert outs[0]["anchor"] < 1e-5 < outs[-1]["anchor"]


def test_anchor_settings_are_checked():
    with pytest.raises(ConfigError, match="w_anchor"):
        LossConfig(w_anchor=-0.1)
