"""The network: cost volume, regression, view transforms, padding, presets."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from online.network import (
    PRESETS,
    MultiscopicNet,
    NetPreset,
    concat_cost_volume,
    get_preset,
    match,
    match_many,
    soft_argmin,
    with_max_disp,
)
from rig.errors import ConfigError

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    n = MultiscopicNet(with_max_disp("small", 16)).eval()
    return n


def _imgs(seed, shape=(1, 3, 32, 48)):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(*shape, generator=g)


def test_cost_volume_pairs_center_u_with_right_u_minus_d():
    fc = torch.arange(10.0).view(1, 1, 1, 10)
    fr = 100 + torch.arange(10.0).view(1, 1, 1, 10)
    cost = concat_cost_volume(fc, fr, 4)
    assert cost.shape == (1, 2, 4, 1, 10)
    assert cost[0, 0, 3, 0].tolist() == fc[0, 0, 0].tolist()
    assert cost[0, 1, 3, 0, 3:].tolist() == fr[0, 0, 0, :7].tolist()
    assert cost[0, 1, 3, 0, :3].tolist() == [0.0, 0.0, 0.0]


def test_soft_argmin_of_a_peaked_cost():
    cost = torch.full((2, 8, 3, 3), -50.0)
    cost[0, 5] = 50.0
    cost[1, 2] = 50.0
    cost[1, 3] = 50.0  # two equal peaks → their mean
    d = soft_argmin(cost)
    assert torch.allclose(d[0], torch.full((1, 3, 3), 5.0))
    assert torch.allclose(d[1], torch.full((1, 3, 3), 2.5))


def test_forward_range_and_shape(net):
    d, s = net(_imgs(0), _imgs(1))
    assert d.shape == s.shape == (1, 1, 32, 48)
    assert d.min() >= 0 and d.max() <= 16
    assert s.abs().max() <= 6.0


def test_forward_rejects_bad_sizes(net):
    with pytest.raises(ValueError, match=r"expected H and W multiples of 16, got 30×48"):
        net(_imgs(0, (1, 3, 30, 48)), _imgs(1, (1, 3, 30, 48)))
    with pytest.raises(ValueError, match="expected center and right"):
        net(_imgs(0), _imgs(1, (1, 3, 32, 64)))


def test_left_is_the_mirrored_right_pair(net):
    c, left = _imgs(0), _imgs(1)
    d, s = match(net, c, left, "left")
    dr, sr = net(c.flip(-1), left.flip(-1))
    torch.testing.assert_close(d, dr.flip(-1))
    torch.testing.assert_close(s, sr.flip(-1))


def test_bottom_and_top_are_transposed_pairs(net):
    c, side = _imgs(0, (1, 3, 48, 32)), _imgs(1, (1, 3, 48, 32))
    d, _ = match(net, c, side, "bottom")
    dt, _ = net(c.transpose(-1, -2), side.transpose(-1, -2))
    torch.testing.assert_close(d, dt.transpose(-1, -2))
    d, _ = match(net, c, side, "top")
    dt, _ = net(c.transpose(-1, -2).flip(-1), side.transpose(-1, -2).flip(-1))
    torch.testing.assert_close(d, dt.flip(-1).transpose(-1, -2))


def test_match_pads_any_size_and_crops_back(net):
    c, r = _imgs(0, (1, 3, 30, 41)), _imgs(1, (1, 3, 30, 41))
    d, s = match(net, c, r, "right")
    assert d.shape == s.shape == (1, 1, 30, 41)
    pad = torch.nn.functional.pad
    dp, _ = net(pad(c, (0, 7, 0, 2), mode="replicate"), pad(r, (0, 7, 0, 2), mode="replicate"))
    torch.testing.assert_close(d, dp[..., :30, :41])


def test_match_many_equals_separate_matches(net):
    c, r, left = _imgs(0), _imgs(1), _imgs(2)
    both = match_many(net, c, {"right": r, "left": left})
    for view, side in (("right", r), ("left", left)):
        d, s = match(net, c, side, view)
        # batch 2 and batch 1 may take different oneDNN kernels: float rounding, ≤ 1e-4 px
        torch.testing.assert_close(both[view][0], d, atol=1e-4, rtol=1e-5)
        torch.testing.assert_close(both[view][1], s, atol=1e-4, rtol=1e-5)


def test_match_rejects_mismatched_views(net):
    with pytest.raises(ValueError, match="expected view 'right' of the center's shape"):
        match(net, _imgs(0), _imgs(1, (1, 3, 32, 40)), "right")
    with pytest.raises(ValueError, match="expected a side view"):
        match(net, _imgs(0), _imgs(1), "front")


def test_matching_a_known_shift_after_a_few_steps_of_supervision():
    # the regression path can express a disparity: a few supervised steps on a constant shift
    torch.manual_seed(0)
    n = MultiscopicNet(with_max_disp("small", 16))
    opt = torch.optim.Adam(n.parameters(), 3e-3)
    g = torch.Generator().manual_seed(5)
    c = torch.rand(2, 3, 32, 64, generator=g)
    r = torch.roll(c, -6, dims=-1)
    for _ in range(30):
        d, _ = n(c, r)
        loss = (d[..., 8:] - 6.0).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    n.eval()
    with torch.no_grad():
        d, _ = n(c, r)
    assert (d[..., 8:] - 6.0).abs().mean() < 1.0


def test_presets():
    assert set(PRESETS) >= {"paper", "small"}
    paper = PRESETS["paper"]
    assert paper.max_disp == 192 and paper.upsample == "cost"
    assert paper.conv2 == (64, 16) and paper.spp_pools == (64, 32, 16, 8) and paper.fusion[1] == 32
    assert PRESETS["small"].max_disp == 64 and PRESETS["small"].upsample == "disparity"
    n = MultiscopicNet("paper")
    assert len(n.features.conv2) == 16 and len(n.hourglasses) == 2
    assert n.uncertainty.in_channels == 192  # 3×3 conv over the upsampled D×H×W cost
    small_params = sum(p.numel() for p in MultiscopicNet("small").parameters())
    assert small_params < sum(p.numel() for p in n.parameters()) / 5
    with pytest.raises(ConfigError, match="expected one of"):
        get_preset("huge")
    with pytest.raises(ConfigError, match="multiple of 16"):
        NetPreset(name="x", max_disp=20)
    with pytest.raises(ConfigError, match="hourglass_layers"):
        NetPreset(name="x", max_disp=64, hourglass_layers=1)


def test_paper_preset_runs_on_a_tiny_input():
    torch.manual_seed(0)
    n = MultiscopicNet(with_max_disp("paper", 32)).eval()
    with torch.no_grad():
        d, s = n(_imgs(0, (1, 3, 32, 32)), _imgs(1, (1, 3, 32, 32)))
    assert d.shape == (1, 1, 32, 32) and 0 <= d.min() and d.max() <= 32
    assert torch.isfinite(s).all()


@pytest.fixture(params=["native", "pytorch"])
def bn_path(request, monkeypatch):
    """Both implementations of the training-mode batch norm: the C kernels (online/native,
    skipped where they do not build) and the PyTorch wide-view fallback."""
    from online import native

    if request.param == "native":
        if native.kernel("rigd_bn_stats") is None:
            pytest.skip("the native kernels did not build here")
    else:
        monkeypatch.setattr(native, "_lib", None)
        monkeypatch.setattr(native, "_tried", True)
    return request.param


@pytest.mark.parametrize("relu", [False, True])
@pytest.mark.parametrize("shape", [(2, 4, 3, 5, 6), (1, 8, 3, 5, 7), (2, 8, 4, 16, 32)])
def test_batchnorm_on_a_channels_last_volume_matches_pytorchs_batchnorm3d(shape, relu, bn_path):
    # BatchNorm3dNDHWC runs the NDHWC volume as a (N·D·H·W, C) matrix, with its own backward
    # on a wide view of it (online/batchnorm.py): the same output, gradients (input, weight,
    # bias) and running statistics as nn.BatchNorm3d (+ ReLU), in training and in eval mode;
    # voxel counts that the wide view divides (4096) and that it does not (105, odd)
    from online.network import BatchNorm3dNDHWC

    torch.manual_seed(0)
    c = shape[1]
    ref, ours = nn.BatchNorm3d(c), BatchNorm3dNDHWC(c, relu=relu)
    with torch.no_grad():
        ref.weight.uniform_(0.5, 1.5)
        ref.bias.normal_()
    ours.load_state_dict(ref.state_dict())
    x = torch.randn(*shape) * 3 + 1
    xl = x.clone().contiguous(memory_format=torch.channels_last_3d).requires_grad_()
    xr = x.clone().requires_grad_()
    for mode in ("train", "eval"):
        getattr(ref, mode)(), getattr(ours, mode)()
        yr, yo = ref(xr), ours(xl)
        if relu:
            yr = torch.relu(yr)
        assert yo.is_contiguous(memory_format=torch.channels_last_3d)
        torch.testing.assert_close(yo, yr)
        g = torch.randn_like(yr)
        gr = torch.autograd.grad(yr, (xr, ref.weight, ref.bias), g)
        go = torch.autograd.grad(yo, (xl, ours.weight, ours.bias), g)
        for a, b in zip(go, gr, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
        for k, v in ref.state_dict().items():
            torch.testing.assert_close(ours.state_dict()[k], v)


@pytest.mark.parametrize("mode", ["train", "eval"])
def test_batchnorm_backward_in_bf16_agrees_with_pytorchs(mode, bn_path):
    # under the CPU autocast the 3D volumes are bf16: the wide-view backward (accumulating in
    # float32) gives PyTorch's bf16 gradients up to bf16's rounding of the result, on the
    # batch's statistics (training) and on the running ones (the daemon's fine-tuning)
    from online.network import BatchNorm3dNDHWC

    torch.manual_seed(1)
    ref, ours = nn.BatchNorm3d(8), BatchNorm3dNDHWC(8, relu=True)
    with torch.no_grad():
        ref.running_mean.normal_()
        ref.running_var.uniform_(0.5, 2.0)
    ours.load_state_dict(ref.state_dict())
    getattr(ref, mode)(), getattr(ours, mode)()
    x = (torch.randn(2, 8, 4, 16, 32) * 2 + 0.5).to(torch.bfloat16)
    g = torch.randn_like(x)
    xr = x.clone().requires_grad_()
    xl = x.clone().contiguous(memory_format=torch.channels_last_3d).requires_grad_()
    yr, yo = torch.relu(ref(xr)), ours(xl)
    assert yo.dtype == torch.bfloat16
    torch.testing.assert_close(yo.float(), yr.float(), rtol=0.02, atol=0.02)
    gr = torch.autograd.grad(yr, (xr, ref.weight, ref.bias), g)
    go = torch.autograd.grad(yo, (xl, ours.weight, ours.bias), g)
    assert go[0].dtype == torch.bfloat16
    for a, b in zip(go, gr, strict=True):
        err = (a.float() - b.float()).abs().max() / b.float().abs().max()
        assert err < 0.01, f"bf16 gradient off by {err:.3%} of its range"


def test_upscale_factor_is_the_power_of_two_that_stays_within_min_width():
    from online.network import MAX_UPSCALE, upscale_factor

    assert upscale_factor(160, 640) == 4
    assert upscale_factor(161, 640) == 2  # 644 would pass 640
    assert upscale_factor(320, 640) == 2
    assert upscale_factor(640, 640) == 1 and upscale_factor(900, 640) == 1
    assert upscale_factor(100, None) == 1
    assert upscale_factor(10, 100_000) == MAX_UPSCALE


class _ConstantNet(nn.Module):
    """A stand-in matcher: disparity 8 px and log σ 0 at whatever size it is given, and the
    size it was given recorded."""

    divisor = 8

    def __init__(self):
        super().__init__()
        self.seen = []

    def forward(self, c, r, g=None):
        self.seen.append((tuple(c.shape[-2:]), None if g is None else g.clone()))
        b, _, h, w = c.shape
        return c.new_full((b, 1, h, w), 8.0), c.new_zeros(b, 1, h, w)


def test_min_width_runs_the_net_upsampled_and_brings_maps_and_hints_back_in_units():
    # ×4: the net sees 4× the size; its 8 px are 2 px at the input's scale, σ 4× smaller; a
    # hint of 1.5 px with density 1 reaches the net as 6 px, density still 1
    from online.network import match_many

    net = _ConstantNet()
    c, r = torch.rand(1, 3, 30, 41), torch.rand(1, 3, 30, 41)
    hint = torch.cat([torch.full((1, 1, 30, 41), 1.5), torch.ones(1, 1, 30, 41)], 1)
    d, s = match_many(net, c, {"right": r}, {"right": hint}, min_width=170)["right"]
    (seen_hw, seen_g), = net.seen
    assert seen_hw[1] >= 164 and seen_hw[0] >= 120  # 41·4 (padded to the divisor)
    assert torch.allclose(seen_g[0, 0, :120, :164], torch.tensor(6.0))
    assert torch.allclose(seen_g[0, 1, :120, :164], torch.tensor(1.0))
    assert d.shape == s.shape == (1, 1, 30, 41)
    assert torch.allclose(d, torch.tensor(2.0)) and torch.allclose(s, torch.tensor(-math.log(4)))
    # no min_width: as given
    d1, _ = match_many(net, c, {"right": r})["right"]
    assert net.seen[-1][0] == (32, 48) and torch.allclose(d1, torch.tensor(8.0))
