"""The guided stage's hole_fill switch (online/refine.py ``GuideStage``, issue 22 item 5): with
a zero head it is the no-network baseline (the hint, its holes row-filled), the net's map plays
no part, weights from before it load with it off, and the stage learns a residual on top of
the fill from the sim's ground truth."""

from __future__ import annotations

import numpy as np
import torch

from online.baseline import fill_holes
from online.refine import GuideStage


def _hint(h: int = 24, w: int = 64, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    valid = (torch.rand(1, 1, h, w, generator=g) > 0.4).float()
    valid[..., 5, :] = 0.0  # a row without any hint: filled down its column
    disp = torch.rand(1, 1, h, w, generator=g) * 20 + 1
    return torch.cat([disp * valid, valid], 1)


def test_a_zero_head_with_hole_fill_gives_the_no_network_baseline_whatever_the_net():
    stage = GuideStage(8, (1, 2), 4.0).eval()
    stage.hole_fill = True
    guide = _hint()
    c, r = torch.rand(1, 3, 24, 64), torch.rand(1, 3, 24, 64)
    want = fill_holes(guide[0, 0].numpy(), guide[0, 1].numpy() > 0.5)  # rigd eval --method proxy
    with torch.no_grad():
        outs = [stage(torch.rand(1, 1, 24, 64) * k, torch.zeros(1, 1, 24, 64), c, r, guide)[0]
                for k in (1.0, 50.0)]
    for d in outs:  # two very different net maps, the same output: the baseline exactly
        np.testing.assert_array_equal(d[0, 0].numpy(), want)
    assert np.isfinite(want).all() and (want[5] > 0).all()


def test_without_the_switch_the_stage_is_as_built_and_the_switch_changes_the_holes():
    torch.manual_seed(0)
    stage = GuideStage(8, (1, 2), 4.0).eval()
    guide, net = _hint(), torch.full((1, 1, 24, 64), 30.0)
    c = torch.rand(1, 3, 24, 64)
    with torch.no_grad():
        off, _ = stage(net, torch.zeros_like(net), c, c, guide)
        stage.hole_fill = True
        on, _ = stage(net, torch.zeros_like(net), c, c, guide)
    valid = guide[:, 1:] > 0.5
    assert torch.equal(on[valid], guide[:, :1][valid])  # the hint where valid, both ways
    torch.testing.assert_close(off[valid], on[valid])  # (net + (hint − net): up to rounding)
    assert not torch.equal(off[~valid], on[~valid])


def test_the_switch_travels_with_the_weights_and_old_weights_load_with_it_off():
    stage = GuideStage(8, (1, 2), 4.0)
    old = {k: v for k, v in stage.state_dict().items() if k != "hole_fill_flag"}
    fresh = GuideStage(8, (1, 2), 4.0)
    fresh.hole_fill = True
    fresh.load_state_dict(old)  # weights written before the switch: strict load, switch off
    assert fresh.hole_fill is False
    fresh.hole_fill = True
    again = GuideStage(8, (1, 2), 4.0)
    again.load_state_dict(fresh.state_dict())
    assert again.hole_fill is True


def test_a_few_supervised_steps_of_the_stage_lower_its_error_in_the_holes():
    # the stage on its own (the net's maps play no part with the switch on), on a tiny sim
    # scene with its real proxy hint and the supervised loss of the pretraining
    from capture.sim import SimConfig, SimRig
    from online.guide import GUIDE_PROXY, map_guides
    from online.proxy import multiscopic_proxy
    from online.supervised import supervised_terms

    torch.manual_seed(0)
    mv = SimRig(SimConfig(width=128, height=64, focal_px=112.0, seed=3)).capture()
    images = {v: mv.images[v] for v in ("left", "center", "right")}
    proxy, keep = multiscopic_proxy(images, {v: 1.0 for v in images}, GUIDE_PROXY)
    gt = torch.from_numpy(mv.gt_disparity.astype(np.float32))[None, None]
    holes = torch.from_numpy(~keep)[None, None] & (gt > 0)
    assert holes.float().mean() > 0.02  # the proxy fails somewhere: a hole to learn
    c, r = (torch.from_numpy(mv.images[v]).permute(2, 0, 1).float().div(255)[None]
            for v in ("center", "right"))
    guide = map_guides(proxy, keep, {"right": 1.0}, ["right"])["right"]
    stage = GuideStage(16, (1, 2, 4, 8, 1), 6.0)
    stage.hole_fill = True
    opt = torch.optim.Adam(stage.parameters(), lr=3e-3)
    net = torch.zeros_like(gt)

    def hole_epe() -> float:
        with torch.no_grad():
            d, _ = stage(net, net, c, r, guide)
        return float((d - gt).abs()[holes].mean())

    start = hole_epe()
    fill = np.abs(fill_holes(proxy, keep) - gt[0, 0].numpy())[holes[0, 0].numpy()].mean()
    np.testing.assert_allclose(start, fill, rtol=1e-6)  # untrained: the row fill
    for _ in range(40):
        d, s = stage(net, net, c, r, guide)
        loss = supervised_terms({"right": (d, s)}, gt)["sup_total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert hole_epe() < 0.8 * start
