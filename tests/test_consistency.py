"""The net's own left–right check (online/consistency.py): the geometry of the check on maps
whose occlusions are known exactly, the fusion of two checked side pairs, and on the sim with
the shipped weights that it takes the foreground out of the occluded background."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from online.consistency import (
    MemoMatcher,
    checked_match,
    checked_sides,
    lr_consistent,
    net_matcher,
    speckles,
)
from online.fusion import fuse_sides
from online.refine import row_fill

W, BG, FG, X0, X1 = 60, 4.0, 10.0, 20, 40  # a foreground bar on columns X0..X1 of a background


def _maps(bleed: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(center→right map, right→center map, the true center map), each (1, 1, 3, W): the bar
    at FG px in front of BG px. The right view sees the bar at columns X0−FG … X1−FG, so the
    center's background on X0−(FG−BG) … X0−1 is hidden there; ``bleed``: the center map puts
    the bar's disparity on that hidden band too, as a net matching one way does."""
    true = torch.full((1, 1, 3, W), BG)
    true[..., X0:X1 + 1] = FG
    center = true.clone()
    if bleed:
        center[..., X0 - int(FG - BG):X0] = FG
    right = torch.full((1, 1, 3, W), BG)
    right[..., X0 - int(FG):X1 + 1 - int(FG)] = FG  # the bar, shifted by its disparity
    return center, right, true


def _failing(ok: torch.Tensor) -> list[int]:
    return sorted(set(torch.nonzero(~ok[0, 0])[:, 1].tolist()))


BAND = list(range(X0 - int(FG - BG), X0))  # the background hidden in the right view


def test_check_flags_exactly_the_bled_band_and_the_fill_restores_the_background():
    center, right, true = _maps(bleed=True)
    ok = lr_consistent(center, right, "right", tau=1.0)
    assert _failing(ok) == BAND
    filled = row_fill(center, ok)
    assert torch.equal(filled, true)  # the band takes the background on its left, not the bar


def test_a_correct_map_fails_only_where_the_side_view_cannot_see_and_the_fill_keeps_it():
    center, right, true = _maps(bleed=False)
    ok = lr_consistent(center, right, "right", tau=0.5)
    assert _failing(ok) == BAND  # an occluded pixel has no match to agree with
    assert torch.equal(row_fill(center, ok), true)
    # a wrong map whose matches leave the image on the left: nothing to check, kept
    wrong = torch.full_like(center, 100.0)
    assert bool(lr_consistent(wrong, right, "right", tau=0.5).all())
    wrong[..., -1] = 50.0  # u − 50 = 9 lies inside: 50 against the right map's BG fails
    assert _failing(lr_consistent(wrong, right, "right", tau=0.5)) == [W - 1]


def test_left_view_is_checked_in_the_mirrored_direction():
    center, right, _ = _maps(bleed=True)
    c, s = center.flip(-1), right.flip(-1)  # the left pair of the mirrored scene
    assert _failing(lr_consistent(c, s, "left", tau=0.5)) == sorted(W - 1 - u for u in BAND)
    assert _failing(lr_consistent(c, s, "right", tau=0.5)) != _failing(
        lr_consistent(c, s, "left", tau=0.5))


@pytest.mark.parametrize("bad", [{"view": "top"}, {"tau": 0.0}])
def test_bad_arguments_name_what_is_wrong(bad):
    center, right, _ = _maps(bleed=False)
    kw = {"view": "right", "tau": 1.0} | bad
    with pytest.raises(ValueError, match=next(iter(bad))):
        lr_consistent(center, right, **kw)


def test_two_checked_sides_take_the_side_that_passes():
    center, right, true = _maps(bleed=True)
    # the left pair sees the band hidden in the right view: its map is the true one, but its σ
    # is larger everywhere, so the unchecked fusion keeps the right pair's bleed. The left view
    # sees the bar at X0+FG … X1+FG (and hides the background just right of it, which the
    # right pair gets right)
    left = torch.full_like(true, BG)
    left[..., X0 + int(FG):X1 + 1 + int(FG)] = FG
    preds = {"right": (center, torch.zeros_like(center)), "left": (true, torch.ones_like(true))}
    checked, passed = checked_sides(preds, {"right": right, "left": left}, tau=1.0)
    assert bool(passed.all())
    assert torch.equal(fuse_sides(checked)[0], true)
    assert not torch.equal(fuse_sides(preds)[0], true)  # without the check the bleed stays


def test_checked_match_matches_each_pair_both_ways_and_fills_what_fails_everywhere():
    center, right, true = _maps(bleed=True)
    img_c, img_r = torch.zeros(1, 3, 3, W), torch.ones(1, 3, 3, W)
    calls = []

    def match(c, sides):  # an oracle matcher: the maps above, by which image is the reference
        (view, _), = sides.items()
        calls.append(view)
        if c is img_c:
            return {"right": (center, torch.zeros_like(center))}
        return {"left": (right, torch.zeros_like(right))}

    # the speckle filter off: this 3-row map is one speckle (test below)
    disp, log_sigma, passed = checked_match(match, img_c, {"right": img_r}, tau=1.0,
                                            speckle_window=0)
    assert calls == ["right", "left"]  # center→right, then right as reference against the center
    assert torch.equal(disp, true)
    assert int((~passed).sum()) == 3 * int(FG - BG)
    assert float(log_sigma.abs().max()) == 0.0  # the penalty taken off where no side passed


def test_speckles_are_sgbms_small_islands_and_the_fill_replaces_them():
    from online.sgbm import SPECKLE_WINDOW

    d = torch.full((1, 1, 40, 60), 5.0)
    d[0, 0, 10:15, 10:15] = 12.0  # 25 px off by 7: a speckle
    d[0, 0, 20:35, 30:50] = 9.0  # 300 px: an object, kept
    d[0, 0, 2:4, 40:42] = 6.5  # within 2 px of its neighbours: part of the plane
    valid = torch.ones_like(d, dtype=torch.bool)
    valid[0, 0, :, 0] = False  # invalid pixels stay out of it
    sp = speckles(d, valid)
    assert int(sp.sum()) == 25 and bool(sp[0, 0, 10:15, 10:15].all())
    assert not bool(speckles(d, valid, window=0).any())
    assert int(speckles(d, valid, window=400).sum()) == 25 + 300  # the object is small too
    # through checked_match: a correct map (a plane both ways) with an island
    plane = torch.full((1, 1, 40, 60), 5.0)
    island = plane.clone()
    island[0, 0, 10:15, 30:35] = 12.0
    back = plane.clone()
    back[0, 0, 10:15, 18:23] = 12.0  # the reverse agrees: the check alone keeps the island
    img_c, img_r = torch.zeros(1, 3, 40, 60), torch.ones(1, 3, 40, 60)

    def match(c, sides):
        (view, _), = sides.items()
        m = island if c is img_c else back
        return {view: (m, torch.zeros_like(m))}

    kept_off = checked_match(match, img_c, {"right": img_r}, tau=1.0, speckle_window=0)
    got, _, kept = checked_match(match, img_c, {"right": img_r}, tau=1.0)
    assert bool(kept_off[2][0, 0, 10:15, 30:35].all()) and SPECKLE_WINDOW == 100
    assert not bool(kept[0, 0, 10:15, 30:35].any())
    assert torch.equal(got, plane)  # the row fill puts the plane back


def test_the_memo_matches_each_image_pair_once_and_gives_the_same_answers():
    center, right, _ = _maps(bleed=True)
    img_c, img_r = torch.zeros(1, 3, 3, W), torch.ones(1, 3, 3, W)
    calls = []

    def match(c, sides):
        (view, img), = sides.items()
        calls.append((view, float(img.mean())))
        return {view: (center if c is img_c else right, torch.zeros_like(center))}

    memo = MemoMatcher(match)
    plain = memo(img_c, {"right": img_r})["right"][0]
    got = checked_match(memo, img_c, {"right": img_r}, tau=1.0)
    assert calls == [("right", 1.0), ("left", 0.0)]  # the plain match was not run again
    assert torch.equal(got[0], checked_match(match, img_c, {"right": img_r}, tau=1.0)[0])
    assert plain is center
    other = torch.full_like(img_r, 2.0)  # another image: matched, not read from the memo
    memo(img_c, {"right": other})
    assert calls[-1] == ("right", 2.0) and len(memo.seen) == 3


def test_the_net_matcher_is_the_networks_unguided_match():
    from online.checkpoint import DEFAULT_WEIGHTS, load_network
    from online.network import match_many

    net = load_network(DEFAULT_WEIGHTS, torch.device("cpu"))
    g = torch.Generator().manual_seed(0)
    c, r = torch.rand(1, 3, 32, 64, generator=g), torch.rand(1, 3, 32, 64, generator=g)
    with torch.no_grad():
        a = net_matcher(net)(c, {"right": r})["right"]
        b = match_many(net, c, {"right": r})["right"]
        up = net_matcher(net, min_width=128)(c, {"right": r})["right"]
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert up[0].shape == a[0].shape and not torch.equal(up[0], a[0])  # min_width reaches it


@pytest.mark.slow
def test_on_the_sim_the_check_lowers_the_occluded_error_of_the_shipped_net():
    from benchmarks.depth_results import sim_set, trainer_from
    from benchmarks.lr_check import score
    from online.checkpoint import DEFAULT_WEIGHTS

    tr = trainer_from(DEFAULT_WEIGHTS, 0.0, 1e-4)
    scenes = sim_set(31, 2, hard=False, size=(320, 240))
    got = score(scenes, tr, [1.0])
    plain, checked = got["net"]["right"], got["lr 1"]["right"]
    assert np.isfinite(plain["occ_bad2"]) and checked["filled"] > 0
    assert checked["occ_bad2"] < 0.8 * plain["occ_bad2"]
    assert checked["bad2"] < plain["bad2"]


def test_the_cli_default_is_the_threshold_chosen_on_the_sim():
    from online.consistency import DEFAULT_TAU
    from rig.app.commands.args import LR_CHECK_PX

    assert LR_CHECK_PX == DEFAULT_TAU  # args.py keeps a literal so that --help imports no torch
