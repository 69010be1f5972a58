"""online/network.py match_auto: a scene whose disparities fill little of the net's range is
matched upsampled, chosen from the net's own first estimate (no label), and comes out more
accurate; a scene that fills it is matched as given, bit for bit."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from benchmarks import train_default
from online.checkpoint import DEFAULT_WEIGHTS, load_network
from online.metrics import disparity_metrics
from online.network import AUTO_MAX_WIDTH, auto_scale_factor, match_auto, match_many


def _first(disp_px: float, shape=(1, 1, 60, 80)) -> dict:
    d = torch.full(shape, disp_px)
    return {"right": (d, torch.zeros(shape))}


def test_the_factor_fills_the_range_and_stops_at_the_width_cap():
    assert auto_scale_factor(_first(7.0), 160, 64) == 4  # 28 px of 48
    assert auto_scale_factor(_first(14.0), 160, 64) == 2  # ×4 would be 56 > 0.75 × 64
    assert auto_scale_factor(_first(31.0), 160, 64) == 1
    assert auto_scale_factor(_first(7.0), AUTO_MAX_WIDTH // 2, 64) == 2  # width-capped
    assert auto_scale_factor(_first(7.0), AUTO_MAX_WIDTH, 64) == 1
    # the highest side view decides: a left view with far larger disparities keeps ×1
    both = {**_first(3.0), "left": (torch.full((1, 1, 60, 80), 40.0), torch.zeros(1, 1, 60, 80))}
    assert auto_scale_factor(both, 160, 64) == 1
    # a few wild pixels (under 0.5 %) do not hold the scene back
    d = torch.full((1, 1, 100, 100), 5.0)
    d.view(-1)[:40] = 60.0
    assert auto_scale_factor({"right": (d, d)}, 160, 64) == 4


def _tensor(img: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float().div(255)[None]


def test_a_small_disparity_scene_is_matched_upsampled_and_more_accurately():
    torch.set_num_threads(2)
    net = load_network(DEFAULT_WEIGHTS, "cpu")
    scenes = train_default._render_sim(n=2, width=640, height=480, focal=560.0, seed=777, hard=False)
    plain, auto = [], []
    for s in scenes:
        # area-downscaled by 4: disparities to ~8 px, where the coarse 4-px slices are crude
        c, r = (cv2.resize(s.images[v], (160, 120), interpolation=cv2.INTER_AREA)
                for v in ("center", "right"))
        gt = cv2.resize(s.extra["gt"], (160, 120), interpolation=cv2.INTER_NEAREST) / 4
        with torch.no_grad():
            d1, _ = match_many(net, _tensor(c), {"right": _tensor(r)})["right"]
            out, f = match_auto(net, _tensor(c), {"right": _tensor(r)})
        assert f == 4
        plain.append(disparity_metrics(d1[0, 0].numpy(), gt)["epe"])
        auto.append(disparity_metrics(out["right"][0][0, 0].numpy(), gt)["epe"])
        assert out["right"][0].shape == d1.shape  # the maps come back at the input's size
    assert np.mean(auto) < 0.8 * np.mean(plain), (plain, auto)

    # the scene at its own size fills the range: matched as given, the same maps
    s = scenes[0]
    c, r = _tensor(s.images["center"]), _tensor(s.images["right"])
    with torch.no_grad():
        ref = match_many(net, c, {"right": r})["right"][0]
        out, f = match_auto(net, c, {"right": r})
    assert f == 1
    torch.testing.assert_close(out["right"][0], ref)
