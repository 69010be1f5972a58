"""The multiscopic proxy: SGBM labels cross-checked between center→left and center→right."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from online.multiscopic import LossConfig, multiscopic_loss
from online.proxy import (
    ProxyConfig,
    hole_runs,
    multiscopic_proxy,
    proxy_fill_loss,
    proxy_loss,
    proxy_stats,
)
from rig.errors import ConfigError


def _texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    """A random texture with structure at several scales (SGBM needs some)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.float32)
    for k in (1, 2, 4, 8):
        noise = rng.random((h // k + 1, w // k + 1, 3)).astype(np.float32)
        img += cv2.resize(noise, (w, h), interpolation=cv2.INTER_LINEAR)[:h, :w] / 4
    return np.clip(img * 255, 0, 255).astype(np.uint8)


def _rig(d: int, h: int = 96, w: int = 160, s_left: float = 1.0, s_right: float = 1.0):
    """A fronto-parallel plane at reference disparity ``d``: I_r(u) = I_c(u + d·s_r) etc.,
    cut from one wide texture so every view has real content."""
    pad = int(d * max(s_left, s_right)) + 1
    big = _texture(h, w + 2 * pad)
    center = big[:, pad:pad + w]
    right = big[:, pad + int(d * s_right):pad + int(d * s_right) + w]
    left = big[:, pad - int(d * s_left):pad - int(d * s_left) + w]
    return {"left": left.copy(), "center": center.copy(), "right": right.copy()}


def test_known_disparity_gives_exact_proxy_on_textured_pixels():
    images = _rig(7)
    proxy, keep = multiscopic_proxy(images, {"left": 1.0, "right": 1.0}, ProxyConfig(max_disp=32))
    assert keep.mean() > 0.5
    np.testing.assert_allclose(proxy[keep], 7.0, atol=0.25)
    assert (proxy[~keep] == 0).all()
    stats = proxy_stats(proxy, keep, np.full(keep.shape, 7.0, np.float32))
    assert stats["epe"] < 0.1 and stats["bad1"] == 0.0


def test_baseline_scaling_brings_both_pairs_to_reference_px():
    # the right camera twice as far: its pair sees 2·d, the proxy stays in reference px
    images = _rig(6, s_right=2.0)
    proxy, keep = multiscopic_proxy(images, {"left": 1.0, "right": 2.0}, ProxyConfig(max_disp=32))
    assert keep.mean() > 0.5
    np.testing.assert_allclose(proxy[keep], 6.0, atol=0.25)


def test_pixels_where_the_pairs_disagree_are_masked():
    images = _rig(7)
    # a patch of the left view replaced by another texture: center→left is wrong there while
    # center→right (and its own LR check) is untouched
    images["left"][30:70, 40:110] = _texture(40, 70, seed=5)
    from online.sgbm import sgbm_disparity

    right_only = sgbm_disparity(images["center"], images["right"], 32, fill=False) > 0
    # cross-checked pixels only: a pixel the left pair's LR check throws out is not kept
    # from the right pair alone (the one-sided labels have their own test below)
    cfg = ProxyConfig(max_disp=32, one_sided=False)
    proxy, keep = multiscopic_proxy(images, {"left": 1.0, "right": 1.0}, cfg)
    # the patch in the center frame: left(u + 7) covers u ∈ [33, 103)
    patch = np.zeros_like(keep)
    patch[34:66, 40:100] = True
    assert right_only[patch].mean() > 0.8  # a pair alone would have kept these pixels
    assert keep[patch].mean() < 0.2
    assert keep[~patch].mean() > 0.4


def _occluder_rig(h: int = 96, w: int = 192, d_bg: int = 4, d_fg: int = 16):
    """A textured background plane at ``d_bg`` behind a textured foreground bar at ``d_fg``
    (reference px, both baselines 1): I_v(u) = I_c(u + s_v·d) per layer, s_r = +1,
    s_l = −1, with the bar drawn over the background in every view. Returns the views, the
    center's ground truth and the background strips hidden in the right / left view."""
    bg, fg = _texture(h, w + 64, seed=1), _texture(h, 64, seed=2)
    x0, x1 = 80, 120  # the bar's columns in the center view
    views, gt = {}, None
    for name, s in (("left", -1), ("center", 0), ("right", 1)):
        img = bg[:, 32 + s * d_bg:32 + s * d_bg + w].copy()
        a, b = x0 - s * d_fg, x1 - s * d_fg
        img[:, a:b] = fg[:, :x1 - x0]
        views[name] = img
        if s == 0:
            gt = np.full((h, w), float(d_bg), np.float32)
            gt[:, x0:x1] = d_fg
    # a center pixel u sees the right view at u − d: the background just left of the bar
    # (u ∈ [x0 − (d_fg − d_bg), x0)) lands under the bar there, and symmetrically on the right
    # side of the bar for the left view
    hidden_r = np.zeros((h, w), bool)
    hidden_r[:, x0 - (d_fg - d_bg):x0] = True
    hidden_l = np.zeros((h, w), bool)
    hidden_l[:, x1:x1 + (d_fg - d_bg)] = True
    return views, gt, hidden_r, hidden_l


def test_one_sided_labels_cover_what_one_side_view_cannot_see():
    views, gt, hidden_r, hidden_l = _occluder_rig()
    scales = {"left": 1.0, "right": 1.0}
    both, keep_both = multiscopic_proxy(views, scales, ProxyConfig(max_disp=32, one_sided=False))
    proxy, keep = multiscopic_proxy(views, scales, ProxyConfig(max_disp=32))
    hidden = hidden_r | hidden_l
    rows = slice(8, -8)  # away from SGBM's top/bottom block border
    # the cross-check cannot keep a pixel one side view does not see ...
    assert keep_both[rows][hidden[rows]].mean() < 0.2
    # ... the one-sided labels do, with the visible side's (correct) value
    assert keep[rows][hidden[rows]].mean() > 0.5
    m = keep & hidden
    assert np.abs(proxy[m] - gt[m]).mean() < 0.5
    # everything the cross-check kept is kept again, with the same value
    assert keep[keep_both].all()
    np.testing.assert_array_equal(proxy[keep_both], both[keep_both])
    assert proxy_stats(proxy, keep, gt)["bad1"] < 2.0


def test_textureless_pixels_are_never_kept():
    # a flat wall: both pairs "agree" on whatever SGBM fills in there
    big = _texture(96, 200)
    big[:, 80:140] = 128
    images = {"left": big[:, 13:173].copy(), "center": big[:, 20:180].copy(),
              "right": big[:, 27:187].copy()}
    _, keep = multiscopic_proxy(images, {"left": 1.0, "right": 1.0}, ProxyConfig(max_disp=32))
    assert not keep[:, 66:114].any()  # the flat band in the center frame, inner part
    assert keep[:, 36:56].mean() > 0.5  # textured, past SGBM's blind first max_disp columns


def test_one_side_view_falls_back_to_the_lr_checked_pair():
    images = _rig(5)
    del images["left"]
    proxy, keep = multiscopic_proxy(images, {"right": 1.0}, ProxyConfig(max_disp=32))
    assert keep.mean() > 0.5
    np.testing.assert_allclose(proxy[keep], 5.0, atol=0.25)


def test_proxy_loss_counts_kept_pixels_only():
    disp = torch.full((1, 1, 4, 4), 3.0, requires_grad=True)
    proxy = torch.full((1, 1, 4, 4), 1.0)
    keep = torch.zeros(1, 1, 4, 4, dtype=torch.bool)
    keep[..., :2, :] = True
    loss = proxy_loss(disp, proxy, keep, eps=0.0)
    assert loss.item() == pytest.approx(2.0)
    loss.backward()
    assert (disp.grad[..., 2:, :] == 0).all() and (disp.grad[..., :2, :] > 0).all()
    with pytest.raises(ValueError, match="one shape"):
        proxy_loss(disp, proxy[..., :3], keep)


def test_proxy_fill_pulls_interior_holes_to_the_background_and_skips_open_ones():
    # one row: kept 7 | hole | kept 3 | hole to the border. The interior hole's target is the
    # background (the smaller neighbour, 3); the open one has no pair of neighbours: no term
    proxy = torch.tensor([[7.0, 0, 0, 3.0, 0, 0]]).view(1, 1, 1, 6)
    keep = proxy > 0
    disp = torch.tensor([[7.0, 5.0, 3.0, 3.0, 9.0, 9.0]]).view(1, 1, 1, 6).requires_grad_()
    loss = proxy_fill_loss(disp, proxy, keep, eps=0.0)
    assert loss.item() == pytest.approx((2.0 + 0.0) / 2)  # pixels 1 and 2 only
    proxy_fill_loss(disp, proxy, keep).backward()  # ε > 0: a gradient at a zero residual
    g = disp.grad.view(-1)
    assert g[1] > 0 and g[2] == 0  # the foreground-side over-estimate is pulled down
    assert (g[[0, 3, 4, 5]] == 0).all()  # kept pixels (the proxy term's) and the open hole
    # nothing to fill: zero, still a graph
    none = proxy_fill_loss(disp, proxy, torch.ones_like(keep))
    assert none.item() == 0.0 and none.requires_grad
    with pytest.raises(ValueError, match="proxy fill: expected"):
        proxy_fill_loss(disp, proxy[..., :3], keep)
    # a hole wider than max_run (a textureless wall, where the fill is a guess) is left out
    assert proxy_fill_loss(disp, proxy, keep, eps=0.0, max_run=1).item() == 0.0
    k = torch.tensor([0, 1, 0, 0, 1, 1, 0, 0, 0]).bool().view(1, 1, 1, -1)
    assert hole_runs(k).view(-1).tolist() == [1, 0, 2, 2, 0, 0, 3, 3, 3]


def test_proxy_fill_weight_adds_its_term_to_the_total():
    images, outputs, proxy = _batch()
    base = multiscopic_loss(images, outputs, {}, LossConfig(w_proxy=0.5), proxy=proxy)
    terms = multiscopic_loss(images, outputs, {}, LossConfig(w_proxy=0.5, w_proxy_fill=0.2),
                             proxy=proxy)
    expected = torch.stack([proxy_fill_loss(outputs[v][0], *proxy)
                            for v in ("right", "left")]).mean()
    torch.testing.assert_close(terms["proxy_fill"], expected)
    torch.testing.assert_close(terms["total"], base["total"] + 0.2 * expected)
    assert "proxy_fill" not in base
    with pytest.raises(ConfigError, match="w_proxy_fill"):
        LossConfig(w_proxy_fill=-0.1)


def _batch(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    images = {v: torch.rand(2, 3, 32, 48, generator=g) for v in ("left", "center", "right")}
    outputs = {v: (torch.rand(2, 1, 32, 48, generator=g) * 4,
                   torch.randn(2, 1, 32, 48, generator=g)) for v in ("left", "right")}
    proxy = (torch.rand(2, 1, 32, 48, generator=g) * 4, torch.rand(2, 1, 32, 48, generator=g) > 0.5)
    return images, outputs, proxy


def test_weight_zero_leaves_the_papers_loss_bit_for_bit():
    images, outputs, proxy = _batch()
    cfg = LossConfig(w_proxy=0.0)
    with_proxy = multiscopic_loss(images, outputs, {}, cfg, proxy=proxy)
    without = multiscopic_loss(images, outputs, {}, cfg)
    assert "proxy" not in with_proxy
    for k in without:
        assert torch.equal(with_proxy[k], without[k]), k


def test_proxy_weight_adds_the_term_to_the_total():
    images, outputs, proxy = _batch()
    base = multiscopic_loss(images, outputs, {}, LossConfig(w_proxy=0.0))
    terms = multiscopic_loss(images, outputs, {}, LossConfig(w_proxy=0.5), proxy=proxy)
    expected = torch.stack([proxy_loss(outputs[v][0], *proxy) for v in ("right", "left")]).mean()
    torch.testing.assert_close(terms["proxy"], expected)
    torch.testing.assert_close(terms["total"], base["total"] + 0.5 * expected)


def test_scene_dataset_caches_and_crops_the_proxy_with_the_views():
    from capture.sim import SimConfig, SimRig
    from online.data import SceneDataset, collate

    mv = SimRig(SimConfig(width=160, height=96, focal_px=140.0, seed=2, supersample=1)).render()
    ds = SceneDataset(scenes=[mv], crop=(64, 96), proxy=ProxyConfig(max_disp=16))
    torch.manual_seed(0)
    a = ds[0]
    full, keep = ds._proxies[0]
    assert a["proxy"].shape == a["proxy_keep"].shape == (1, 64, 96)
    # the crop's proxy is the full proxy at the crop's window: find it by the center image
    c = torch.from_numpy(mv.images["center"]).permute(2, 0, 1).float() / 255
    hits = [(y, x) for y in range(96 - 64 + 1) for x in range(160 - 96 + 1)
            if torch.equal(c[:, y:y + 64, x:x + 96], a["images"]["center"])]
    (y, x), = hits
    assert torch.equal(a["proxy"], full[:, y:y + 64, x:x + 96])
    assert ds._proxies[0][0] is full  # computed once
    b = collate([a, ds[0]])
    assert b["proxy"].shape == (2, 1, 64, 96) and b["proxy_keep"].dtype == torch.bool
    assert keep.float().mean() > 0.3
