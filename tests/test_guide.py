"""The guided refinement: the multiscopic proxy as each pair's hint, its dropout, old weights
loading unchanged, the hint reaching the net in every pair's frame, and a stage that learns
to follow it across a depth edge."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from online.guide import drop_guide, pair_guides, scene_guides
from online.network import MultiscopicNet, get_preset, match_many
from online.refine import RefineStage, anchor_offset
from online.trainer import TrainConfig, Trainer
from online.warp import sample_shifted


def test_pair_guides_scale_the_reference_proxy_into_each_pairs_units():
    proxy = torch.full((2, 1, 4, 6), 3.0)
    keep = torch.zeros(2, 1, 4, 6, dtype=torch.bool)
    keep[:, :, 1:3, 2:5] = True
    g = pair_guides(proxy, keep, {"right": torch.tensor([1.0, 1.0]),
                                  "left": torch.tensor([2.0, 0.5])}, ["right", "left"])
    assert set(g) == {"right", "left"} and g["left"].shape == (2, 2, 4, 6)
    assert torch.equal(g["right"][:, 1:].bool(), keep)
    assert g["left"][0, 0, 1, 2] == 6.0 and g["left"][1, 0, 1, 2] == 1.5
    assert (g["left"][:, :1][~keep] == 0).all()  # no value where there is no hint


def test_drop_guide_drops_whole_samples_and_tiles_and_nothing_else():
    keep = torch.ones(64, 1, 32, 32, dtype=torch.bool)
    assert not drop_guide(keep, 1.0, 0.0, 8).any()
    assert drop_guide(keep, 0.0, 0.0, 8).all()
    g = torch.Generator().manual_seed(0)
    out = drop_guide(keep, 0.0, 0.5, 8, generator=g)
    tiles = out.float().reshape(64, 1, 4, 8, 4, 8)
    per_tile = tiles.mean((3, 5))
    assert ((per_tile == 0) | (per_tile == 1)).all()  # whole tiles, never part of one
    assert 0.4 < per_tile.mean() < 0.6
    sparse = torch.rand(4, 1, 32, 32, generator=g) > 0.5
    assert not (drop_guide(sparse, 0.0, 0.5, 8) & ~sparse).any()  # never adds a hint


def test_unguided_weights_load_into_the_guided_net_and_predict_the_same_without_a_hint():
    torch.manual_seed(0)
    p = get_preset("small")
    assert p.guided
    old = MultiscopicNet(p.__class__(**{**p.__dict__, "guided": False})).eval()
    for st in old.refinement.stages:  # trained-looking heads, not the zero init
        nn.init.normal_(st.head.weight, std=0.05)
    new = MultiscopicNet(p).eval()
    new.load_state_dict(old.state_dict())  # no guide_stage.* keys in it: the stage as built
    c, r = torch.rand(1, 3, 32, 64), torch.rand(1, 3, 32, 64)
    no_hint = torch.zeros(1, 2, 32, 64)
    with torch.no_grad():
        want = old(c, r)
        for got in (new(c, r), new(c, r, no_hint)):
            torch.testing.assert_close(got[0], want[0])
            torch.testing.assert_close(got[1], want[1])


def test_a_valid_hint_takes_the_estimates_place_before_the_stage():
    # zero head: the stage passes its (hinted) input through, so the output is the hint
    # where it is valid and the net's own estimate elsewhere
    stage = RefineStage(8, (1,), 6.0, guided=True)
    d = torch.full((1, 1, 8, 16), 3.0)
    hint = torch.zeros(1, 2, 8, 16)
    hint[:, 0, :, :8], hint[:, 1, :, :8] = 7.5, 1.0
    img = torch.rand(1, 3, 8, 16)
    out, _ = stage(d, torch.zeros_like(d), img, img, hint)
    assert (out[..., :8] == 7.5).all() and (out[..., 8:] == 3.0).all()


class _EchoGuide(nn.Module):
    """Stands in for the net: returns the hint's disparity channel as its disparity."""

    divisor = 16

    def forward(self, center, right, guide=None):
        return guide[:, :1], guide[:, 1:]


@pytest.mark.parametrize("view", ["right", "left", "bottom", "top"])
def test_match_many_hands_each_pair_its_hint_in_the_pairs_frame(view):
    # a hint with structure in both axes, on an image that needs padding: what comes back in
    # the center's frame must be the hint itself, so it went in where the pair's pixels are
    h, w = 20, 36
    d = torch.arange(h * w, dtype=torch.float32).view(1, 1, h, w)
    guide = torch.cat([d, torch.ones_like(d)], 1)
    c = torch.rand(1, 3, h, w)
    out = match_many(_EchoGuide(), c, {view: c}, {view: guide})
    torch.testing.assert_close(out[view][0], d)


def test_a_view_without_a_hint_gets_none_beside_one_with_it():
    h, w = 16, 32
    g = torch.cat([torch.full((1, 1, h, w), 5.0), torch.ones(1, 1, h, w)], 1)
    c = torch.rand(1, 3, h, w)
    out = match_many(_EchoGuide(), c, {"right": c, "left": c}, {"right": g})
    assert (out["right"][0] == 5.0).all() and (out["left"][0] == 0).all()
    assert (out["left"][1] == 0).all()  # its validity channel: no hint


def test_a_guided_stage_learns_to_undo_wrong_hints_from_the_photometric_error():
    # a textured pair at 3 px; the hint is right except on 4×4 patches where it says 5 px
    # (a proxy's rare wrong matches). Substituted as is, those patches are off by 2 px;
    # trained on the photometric loss alone, the stage learns to see and undo them.
    torch.manual_seed(0)
    h, w = 32, 96
    g = torch.Generator().manual_seed(0)
    x = torch.rand(1, 3, h // 4, w // 4, generator=g)
    center = F.interpolate(x, (h, w), mode="bicubic", align_corners=False).clamp(0, 1)
    true = torch.full((1, 1, h, w), 3.0)
    right = sample_shifted(center, true)  # I_c(u) = I_r(u − D)
    stage = RefineStage(16, (1, 2, 4), 6.0, guided=True)
    opt = torch.optim.Adam(stage.parameters(), lr=3e-3)
    s0 = torch.zeros_like(true)
    inner = (..., slice(4, -4), slice(8, -8))  # away from the borders the warp clamps

    def hint(gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        coarse = torch.rand(1, 1, h // 4, w // 4, generator=gen) < 0.15
        wrong = F.interpolate(coarse.float(), scale_factor=4) > 0
        return torch.cat([torch.where(wrong, true + 2.0, true), torch.ones_like(true)], 1), wrong

    probe, wrong = hint(torch.Generator().manual_seed(9))
    wrong[..., :4, :] = wrong[..., -4:, :] = False
    wrong[..., :8] = wrong[..., -8:] = False

    def err() -> float:
        with torch.no_grad():
            d, _ = stage(true, s0, center, right, probe)
        return (d - true)[wrong].abs().mean().item()

    before = err()
    losses = []
    for _ in range(300):
        d, _ = stage(true, s0, center, right, hint(g)[0])
        loss = (sample_shifted(right, -d) - center)[inner].abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert before == pytest.approx(2.0)
    assert np.mean(losses[-20:]) < 0.3 * np.mean(losses[:20])
    assert err() < 0.3, (before, err())


def test_trainer_guides_with_the_batch_proxy_and_predict_uses_a_given_hint():
    torch.manual_seed(0)
    t = Trainer(TrainConfig(preset="small", batch=1, crop=(32, 64)), device="cpu")
    assert t.guided
    for st in t.net.refinement.stages:  # a hint that changes the output once heads are live
        nn.init.normal_(st.head.weight, std=0.1)
    c = torch.rand(1, 3, 32, 64)
    hint = {"right": torch.cat([torch.full((1, 1, 32, 64), 12.0), torch.ones(1, 1, 32, 64)], 1)}
    a = t.predict({"center": c, "right": c})["right"][0]
    b = t.predict({"center": c, "right": c}, hint)["right"][0]
    assert not torch.allclose(a, b)
    off = Trainer(TrainConfig(preset="small", batch=1, crop=(32, 64), guide=False), device="cpu")
    off.net.load_state_dict(t.net.state_dict())
    torch.testing.assert_close(off.predict({"center": c, "right": c}, hint)["right"][0], a)
    batch = {"images": {"center": c, "right": c}, "scales": {"right": torch.ones(1)},
             "proxy": torch.full((1, 1, 32, 64), 12.0),
             "proxy_keep": torch.ones(1, 1, 32, 64, dtype=torch.bool)}
    terms = t.step(batch)
    assert terms["skipped"] == 0.0 and np.isfinite(terms["total"])


def test_scene_guides_of_a_textured_pair_are_the_true_disparity():
    rng = np.random.default_rng(0)
    h, w, d = 64, 160, 6
    base = (rng.random((h, w + 2 * d, 3)) * 255).astype(np.uint8)
    base = np.repeat(np.repeat(base[::2, ::2], 2, 0), 2, 1)[:h, : w + 2 * d]
    center = np.ascontiguousarray(base[:, d: d + w])
    right = np.ascontiguousarray(base[:, 2 * d: 2 * d + w])  # I_c(u) = I_r(u − d)
    left = np.ascontiguousarray(base[:, :w])  # I_c(u) = I_l(u + d)
    g = scene_guides({"left": left, "center": center, "right": right},
                     {"left": 1.0, "right": 1.0})
    for v in ("left", "right"):
        valid = g[v][0, 1] > 0
        assert valid.float().mean() > 0.5
        assert (g[v][0, 0][valid] - d).abs().mean() < 0.25


def test_an_unguided_checkpoint_gives_a_guided_output_of_hint_where_valid_else_the_net():
    torch.manual_seed(0)
    p = get_preset("small")
    old = MultiscopicNet(p.__class__(**{**p.__dict__, "guided": False})).eval()
    new = MultiscopicNet(p).eval()
    new.load_state_dict(old.state_dict())
    c, r = torch.rand(1, 3, 32, 64), torch.rand(1, 3, 32, 64)
    valid = torch.zeros(1, 1, 32, 64)
    valid[..., :, :20] = 1.0
    hint = torch.cat([torch.full((1, 1, 32, 64), 9.0) * valid, valid], 1)
    with torch.no_grad():
        d_net, _ = new(c, r)
        d, _ = new(c, r, hint)
        off = anchor_offset((hint[:, :1] - d_net) * valid, valid, new.guide_stage.anchor_sigma)
        # re-anchored, then no nearer than the row's background (the hints, 9 px) + 1 px
        want = (d_net + off).clamp_max(9.0 + new.guide_stage.hole_cap_px).clamp_min(0)
    assert (d[..., :20] == 9.0).all()
    torch.testing.assert_close(d[..., 20:], want[..., 20:])


def test_background_fill_is_the_smaller_nearest_valid_value_on_each_row():
    from online.refine import background_fill
    from online.sgbm import fill_invalid

    rng = np.random.default_rng(0)
    for density in (0.05, 0.3, 0.9):
        d = rng.uniform(1, 50, (2, 1, 9, 40)).astype(np.float32)
        ok = rng.random(d.shape) < density
        ok[0, 0, 3] = False  # a row without any hint: no fill (+inf)
        got = background_fill(torch.from_numpy(d), torch.from_numpy(ok)).numpy()
        assert np.isinf(got[0, 0, 3]).all()
        for b in range(2):  # the same as the numpy fill of SGBM maps (0 = none there)
            want = fill_invalid(np.where(ok[b, 0], d[b, 0], 0.0))
            np.testing.assert_allclose(np.where(np.isfinite(got[b, 0]), got[b, 0], 0.0), want)


def test_the_guided_stage_keeps_the_foreground_out_of_an_occlusion_hole():
    # a foreground square at 20 px on a 5 px background; the hint has a hole where the right
    # view cannot see the background (left of the square) and the net's map bleeds the
    # foreground into it: the stage caps the hole at the background + 1 px and leaves a hole
    # whose net value is already behind the background as it is
    from online.refine import GuideStage

    stage = GuideStage(8, (1, 2), 4.0).eval()
    h, w = 24, 64
    truth = torch.full((1, 1, h, w), 5.0)
    truth[..., 6:18, 30:46] = 20.0
    valid = torch.ones(1, 1, h, w)
    valid[..., 6:18, 14:30] = 0.0  # the occlusion strip beside the square
    valid[..., 0:2, 50:60] = 0.0  # a hole on the background, far from the square
    net = F.avg_pool2d(F.pad(truth, (8, 8, 0, 0), mode="replicate"), (1, 17), 1)  # blurred
    net[..., 0:2, 50:60] = 3.0  # the net behind the background there
    guide = torch.cat([truth * valid, valid], 1)
    c = torch.rand(1, 3, h, w)
    with torch.no_grad():
        d, _ = stage(net, torch.zeros_like(net), c, c, guide)
    hole = valid == 0
    assert (d[hole & (net > 6.0)] <= 6.0 + 1e-5).all()  # the bleeding is cut at 5 + 1 px
    assert (net[..., 6:18, 14:30] > 6.0).float().mean() > 0.3  # there was bleeding to cut
    assert torch.all(d[..., 0:2, 50:60] < 5.0)  # behind the background: kept (re-anchored)
    assert torch.equal(d[~hole], truth[~hole])  # the hint where it is valid


def test_a_hole_open_to_the_image_border_goes_uncapped_only_when_asked():
    # the left-border strip that the right view cannot see (no hint to its left on the row)
    # and an interior hole, the net's map at 20 px in both, the hint at 5 px around them
    from online.refine import GuideStage, background_fill

    h, w = 8, 48
    valid = torch.ones(1, 1, h, w)
    valid[..., :10] = 0.0  # open to the border
    valid[..., 25:32] = 0.0  # interior
    hint = torch.cat([torch.full((1, 1, h, w), 5.0) * valid, valid], 1)
    net = torch.where(valid > 0.5, 5.0, 20.0)  # agrees with the hint: nothing to re-anchor
    ok = valid > 0.5
    both = background_fill(hint[:, :1], ok, both_sides=True)
    assert torch.isinf(both[..., :10]).all() and torch.equal(both[..., 25:32],
                                                              torch.full((1, 1, h, 7), 5.0))
    assert torch.equal(background_fill(hint[:, :1], ok)[..., :10], torch.full((1, 1, h, 10), 5.0))
    stage = GuideStage(8, (1, 2), 4.0).eval()
    c = torch.rand(1, 3, h, w)
    with torch.no_grad():
        capped, _ = stage(net, torch.zeros_like(net), c, c, hint)
        stage.cap_border_holes = False
        opened, _ = stage(net, torch.zeros_like(net), c, c, hint)
    cap = 5.0 + stage.hole_cap_px
    assert (capped[..., :10] <= cap + 1e-5).all() and (opened[..., :10] > cap + 5).all()
    assert (opened[..., 25:32] <= cap + 1e-5).all()  # interior holes stay capped
    assert torch.equal(opened[..., 10:25], capped[..., 10:25])  # the hint where valid


def test_guide_only_training_moves_the_guided_stage_alone():
    torch.manual_seed(0)
    t = Trainer(TrainConfig(preset="small", max_disp=16, batch=1, crop=(32, 64),
                            trainable="guide", guide_train=True), device="cpu")
    before = {k: v.clone() for k, v in t.net.state_dict().items()}
    c = torch.rand(1, 3, 32, 64)
    batch = {"images": {"center": c, "right": c.roll(2, -1)}, "scales": {"right": torch.ones(1)},
             "proxy": torch.full((1, 1, 32, 64), 2.0),
             "proxy_keep": torch.rand(1, 1, 32, 64) > 0.3}
    for _ in range(3):
        t.step(batch)
    changed = {k for k, v in t.net.state_dict().items() if not torch.equal(v, before[k])}
    assert changed and all(k.startswith("guide_stage.") for k in changed), sorted(changed)[:4]


def test_anchor_offset_carries_the_hints_correction_into_a_hole_and_no_further():
    # the net is 1.5 px low everywhere; hints around a hole say so: inside the hole the
    # offset is the same 1.5 px, and far from any hint it is 0 (nothing to anchor to)
    h, w = 40, 200
    valid = torch.zeros(1, 1, h, w)
    valid[..., :, :60] = 1.0
    valid[..., 15:25, 25:35] = 0.0  # a hole inside the hinted area
    moved = 1.5 * valid
    off = anchor_offset(moved, valid, 4.0)
    assert torch.allclose(off[..., 15:25, 25:35], torch.tensor(1.5), atol=1e-4)
    assert (off[..., 150:] == 0).all()


def test_training_steps_pass_no_hint_unless_guide_train():
    calls = []

    class Spy(Trainer):
        def _outputs(self, images, views, guides=None):
            calls.append(guides is not None)
            return super()._outputs(images, views, guides)

    c = torch.rand(1, 3, 32, 64)
    batch = {"images": {"center": c, "right": c}, "scales": {"right": torch.ones(1)},
             "proxy": torch.full((1, 1, 32, 64), 2.0),
             "proxy_keep": torch.ones(1, 1, 32, 64, dtype=torch.bool)}
    for flag in (False, True):
        Spy(TrainConfig(preset="small", max_disp=16, batch=1, crop=(32, 64), guide_train=flag),
            device="cpu").step(batch)
    assert calls == [False, True]


def test_a_checkpoint_from_before_the_guided_stage_resumes_with_its_adam_state(tmp_path):
    # a user's checkpoints/latest.pt of last round: unguided net, Adam moments for its
    # parameters; the guided net has more parameters (the stage comes last)
    from dataclasses import replace

    from online.checkpoint import load_checkpoint, save_checkpoint

    torch.manual_seed(0)
    unguided = replace(get_preset("small"), guided=False, max_disp=16)
    cfg = TrainConfig(preset="small", max_disp=16, batch=1, crop=(32, 64))
    old = Trainer(cfg, net=MultiscopicNet(unguided), device="cpu")
    c = torch.rand(1, 3, 32, 64)
    batch = {"images": {"center": c, "right": c.roll(2, -1)}, "scales": {"right": torch.ones(1)}}
    old.step(batch)
    save_checkpoint(tmp_path / "latest.pt", old)
    new = Trainer(cfg, device="cpu")
    load_checkpoint(tmp_path / "latest.pt", new)
    assert new.step_count == 1
    w = "features.conv0.0.body.0.weight"
    moments = new.optimizer.state[dict(new.net.named_parameters())[w]]["exp_avg"]
    old_moments = old.optimizer.state[dict(old.net.named_parameters())[w]]["exp_avg"]
    assert torch.equal(moments, old_moments)  # kept, on the right parameter
    assert new.step(batch)["skipped"] == 0.0 and new.step_count == 2
