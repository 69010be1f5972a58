"""The stereo network: a trimmed PSMNet with an uncertainty head (paper, supplementary table).

One network matches the center view against a side view to its *right*: for center pixel
``u`` it predicts disparity ``D ≥ 0`` with ``I_c(u) ≈ I_r(u − D)`` and ``log σ``, the log of
the photometric uncertainty used by the uncertainty-aware losses. Other views reuse the same
weights through a mirror (``left``) or a transpose (``bottom``/``top``), see :func:`match`.

Two presets:

- ``paper``: the supplementary table. Conv0 (stride 2) → Conv1 ×3 → Conv2 ×16 (stride 2) →
  Conv3 ×3 (dilation 2) → Conv4 ×3 (dilation 4), SPP branches pooled 64/32/16/8, fusion to 32
  channels, concatenation cost volume (64 channels) over D/4, four 3D convs, two stacked
  hourglasses whose outputs are added, trilinear upsampling of the cost to D×H×W, softmax +
  soft-argmin, and a 3×3 conv on the upsampled cost for log σ. Max disparity 192.
- ``small``: the same structure, narrower and shallower (max disparity 64), and — where the
  paper's net spends its time on CPU — the cost volume is *not* upsampled: softmax + soft-argmin
  run at 1/4 resolution and the disparity and log σ maps are upsampled instead (a factor D
  fewer values to interpolate and back-propagate through).

Every layer of the table marked ``[3×3, c] * n`` is ``n`` conv-BN-ReLU layers here, each with a
residual skip where input and output shapes agree (it trains faster from scratch; PSMNet's
basic blocks have the same skip).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from online.batchnorm import BatchNorm3dNDHWC
from online.refine import GuideStage, Refinement
from rig.errors import ConfigError

# log σ is clamped softly to this range: σ ∈ [e^-6, e^6] covers any photometric residual on
# [0, 1] images, and a tanh clamp keeps a gradient where a hard clamp would kill it.
LOG_SIGMA_LIMIT = 6.0


@dataclass(frozen=True)
class NetPreset:
    """Architecture hyper-parameters. Channel counts follow the paper's table names.

    max_disp: largest disparity in px at full resolution (multiple of 4 · 2**n_down3d).
    conv0..conv4: (channels, layers) of the feature blocks; conv0 has stride 2, conv2 stride 2.
    spp_pools: average-pool window sizes of the pyramid branches (at 1/4 resolution).
    spp_channels: channels per pyramid branch.
    fusion: (hidden, out) channels of the 3×3 + 1×1 fusion; the cost volume has 2·out channels.
    conv3d: (channels, layers) of the 3D convs before the hourglasses.
    hourglass_channels: channels inside each hourglass (the table: 64).
    hourglass_layers: 3D conv layers per hourglass before the deconvs (the table: 4).
    n_hourglass: stacked hourglasses whose output volumes are added (the table: 2).
    upsample: "cost" — trilinear upsampling of the cost volume to D×H×W, regression at full
        resolution (the paper); "disparity" — regression at 1/4 resolution, then the maps are
        brought to full resolution by the refinement stages, or bilinearly (fast).
    hourglass_up: "deconv" — stride-2 transposed 3D convs back up in the hourglass (the
        table); "trilinear" — trilinear ×2 then a 3×3×3 conv. A 3×3 kernel at stride 2
        overlaps unevenly (the checkerboard of Odena et al. 2016): its period-2 pattern at 1/4
        resolution was the 8 px grid over the small net's disparity maps.
    refine: channels of each edge-aware refinement stage (online/refine.py), coarsest first;
        () = none. Two stages bring the 1/4 maps to full resolution with sub-pixel detail.
    refine_dilations: the dilated residual blocks of every refinement stage.
    guided: a guided stage after the refinement takes a sparse disparity hint (the
        multiscopic SGBM proxy, online/refine.py ``GuideStage``); without a hint it is skipped.
    """

    name: str
    max_disp: int
    conv0: tuple[int, int] = (32, 1)
    conv1: tuple[int, int] = (32, 3)
    conv2: tuple[int, int] = (64, 16)
    conv3: tuple[int, int] = (128, 3)
    conv4: tuple[int, int] = (128, 3)
    spp_pools: tuple[int, ...] = (64, 32, 16, 8)
    spp_channels: int = 32
    fusion: tuple[int, int] = (128, 32)
    conv3d: tuple[int, int] = (32, 4)
    hourglass_channels: int = 64
    hourglass_layers: int = 4
    n_hourglass: int = 2
    upsample: str = "cost"
    hourglass_up: str = "deconv"
    refine: tuple[int, ...] = ()
    refine_dilations: tuple[int, ...] = (1, 2, 4, 8, 1)
    guided: bool = False

    def __post_init__(self) -> None:
        if self.hourglass_up not in ("deconv", "trilinear"):
            raise ConfigError(
                f"preset {self.name!r}: expected hourglass_up 'deconv' or 'trilinear', "
                f"got {self.hourglass_up!r}"
            )
        if self.refine and (self.upsample != "disparity" or len(self.refine) > 2):
            raise ConfigError(
                f"preset {self.name!r}: refinement needs upsample 'disparity' and at most two "
                f"stages (1/4 → 1/2 → 1), got upsample {self.upsample!r}, refine {self.refine}"
            )
        if self.upsample not in ("cost", "disparity"):
            raise ConfigError(
                f"preset {self.name!r}: expected upsample 'cost' or 'disparity', got {self.upsample!r}"
            )
        if self.hourglass_layers < 2 or self.n_hourglass < 1:
            raise ConfigError(
                f"preset {self.name!r}: expected hourglass_layers ≥ 2 (two halvings) and "
                f"n_hourglass ≥ 1, got {self.hourglass_layers} and {self.n_hourglass}"
            )
        if self.max_disp <= 0 or self.max_disp % 16:
            raise ConfigError(
                f"preset {self.name!r}: expected max_disp a positive multiple of 16, "
                f"got {self.max_disp}"
            )

    @property
    def divisor(self) -> int:
        """Input H and W must be multiples of this (1/4 features, two hourglass halvings)."""
        return 16


PRESETS: dict[str, NetPreset] = {
    "paper": NetPreset(name="paper", max_disp=192),
    "small": NetPreset(
        name="small",
        max_disp=64,
        conv0=(16, 1),
        conv1=(16, 1),
        conv2=(32, 2),
        conv3=(32, 1),
        conv4=(32, 1),
        spp_channels=8,
        fusion=(32, 12),
        conv3d=(8, 2),
        hourglass_channels=16,
        hourglass_layers=2,
        n_hourglass=2,
        upsample="disparity",
        hourglass_up="trilinear",
        refine=(24, 16),
        refine_dilations=(1, 2, 4, 8, 1),
        guided=True,
    ),
}


def get_preset(preset: str | NetPreset) -> NetPreset:
    """The preset named ``preset`` (or ``preset`` itself); unknown name → ConfigError."""
    if isinstance(preset, NetPreset):
        return preset
    if preset not in PRESETS:
        raise ConfigError(f"network preset: expected one of {sorted(PRESETS)}, got {preset!r}")
    return PRESETS[preset]


def with_max_disp(preset: str | NetPreset, max_disp: int) -> NetPreset:
    """A copy of ``preset`` with another max disparity (same weights shape: the 3D convs do
    not depend on D, so weights transfer between max disparities)."""
    return replace(get_preset(preset), max_disp=max_disp)


# ---------------------------------------------------------------------------------------------
# building blocks


def _conv_bn(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=False),
        nn.BatchNorm2d(cout),
    )


class _Layer2d(nn.Module):
    """conv3×3-BN-ReLU with a residual skip where shapes agree."""

    def __init__(self, cin: int, cout: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        self.body = _conv_bn(cin, cout, stride, dilation)
        self.skip = cin == cout and stride == 1

    def forward(self, x: Tensor) -> Tensor:
        y = self.body(x)
        return F.relu(y + x if self.skip else y, inplace=True)


def _block(cin: int, spec: tuple[int, int], stride: int = 1, dilation: int = 1) -> nn.Sequential:
    cout, n = spec
    layers = [_Layer2d(cin, cout, stride, dilation)]
    layers += [_Layer2d(cout, cout, 1, dilation) for _ in range(n - 1)]
    return nn.Sequential(*layers)


def _conv3d_bn(cin: int, cout: int, stride: int = 1, relu: bool = True) -> nn.Sequential:
    # the ReLU is fused into the BatchNorm (online/batchnorm.py); indices 0 (conv) and 1 (BN)
    # are those of the state dicts saved when it was a module of its own
    return nn.Sequential(
        nn.Conv3d(cin, cout, 3, stride, padding=1, bias=False),
        BatchNorm3dNDHWC(cout, relu=relu),
    )


class FeatureExtractor(nn.Module):
    """(B, 3, H, W) → (B, fusion_out, H/4, W/4): Conv0–Conv4, SPP, fusion."""

    def __init__(self, p: NetPreset):
        super().__init__()
        self.conv0 = _block(3, p.conv0, stride=2)
        self.conv1 = _block(p.conv0[0], p.conv1)
        self.conv2 = _block(p.conv1[0], p.conv2, stride=2)
        self.conv3 = _block(p.conv2[0], p.conv3, dilation=2)
        self.conv4 = _block(p.conv3[0], p.conv4, dilation=4)
        self.pools = p.spp_pools
        self.branches = nn.ModuleList(
            nn.Sequential(
                nn.Conv2d(p.conv4[0], p.spp_channels, 3, padding=1, bias=False),
                nn.BatchNorm2d(p.spp_channels),
                nn.ReLU(inplace=True),
            )
            for _ in p.spp_pools
        )
        cat = p.conv2[0] + p.conv4[0] + p.spp_channels * len(p.spp_pools)
        self.fusion = nn.Sequential(
            nn.Conv2d(cat, p.fusion[0], 3, padding=1, bias=False),
            nn.BatchNorm2d(p.fusion[0]),
            nn.ReLU(inplace=True),
            nn.Conv2d(p.fusion[0], p.fusion[1], 1, bias=False),
        )

    def forward(self, x: Tensor) -> Tensor:
        x = self.conv1(self.conv0(x))
        c2 = self.conv2(x)
        c4 = self.conv4(self.conv3(c2))
        h, w = c4.shape[-2:]
        parts = [c2, c4]
        for k, branch in zip(self.pools, self.branches, strict=True):
            # a window larger than the map pools the whole map (small crops, tests)
            kh, kw = min(k, h), min(k, w)
            y = F.avg_pool2d(c4, (kh, kw), (kh, kw), ceil_mode=True)
            y = branch(y)
            parts.append(F.interpolate(y, (h, w), mode="bilinear", align_corners=False))
        return self.fusion(torch.cat(parts, 1))


def concat_cost_volume(fc: Tensor, fr: Tensor, n_disp: int) -> Tensor:
    """Concatenation cost volume. fc, fr: (B, C, h, w) → (B, 2C, n_disp, h, w) where slice d
    pairs the center feature at u with the right feature at u − d (zeros where u − d < 0).

    Built from one broadcast and ``n_disp`` padded shifts rather than per-slice in-place writes:
    the backward of the slice writes (autograd CopySlices) cost more than the 3D convs on CPU.
    """
    b, c, h, w = fc.shape
    shifted = [F.pad(fr, (d, 0))[..., :w] for d in range(n_disp)]
    right = torch.stack(shifted, 2)
    center = fc.unsqueeze(2).expand(b, c, n_disp, h, w)
    return torch.cat([center, right], 1)


def _up3d(cin: int, cout: int, mode: str) -> nn.Sequential:
    """×2 upsampling of a (B, C, D, H, W) volume then BN (no ReLU: a skip is added first)."""
    if mode == "deconv":
        conv: list[nn.Module] = [
            nn.ConvTranspose3d(cin, cout, 3, 2, 1, output_padding=1, bias=False)]
    else:
        conv = [nn.Upsample(scale_factor=2.0, mode="trilinear", align_corners=False),
                nn.Conv3d(cin, cout, 3, padding=1, bias=False)]
    return nn.Sequential(*conv, BatchNorm3dNDHWC(cout))


class Hourglass(nn.Module):
    """3D hourglass (two stride-2 stages, two ×2 upsamplings back) with a skip from its input."""

    def __init__(self, cin: int, ch: int, n_layers: int, up: str = "deconv"):
        super().__init__()
        # n_layers convs: the 1st and 3rd (if present) downsample, as in PSMNet's hourglass
        layers = []
        c = cin
        for i in range(n_layers):
            stride = 2 if i in (0, 2) or (n_layers == 2 and i == 1) else 1
            layers.append(_conv3d_bn(c, ch, stride))
            c = ch
        self.down = nn.ModuleList(layers)
        self.n_down = sum(1 for m in layers if m[0].stride[0] == 2)
        self.up1 = _up3d(ch, ch, up)
        self.up2 = _up3d(ch, cin, up)

    def forward(self, x: Tensor) -> Tensor:
        skips = []
        y = x
        for m in self.down:
            if m[0].stride[0] == 2:
                skips.append(y)
            y = m(y)
        # skips[1] is the half-resolution map, skips[0] the input
        y = F.relu(self.up1(y) + skips[1], inplace=True)
        return F.relu(self.up2(y) + x, inplace=True)


def soft_argmin(cost: Tensor) -> Tensor:
    """(B, D, H, W) matching cost (higher = better match) → (B, 1, H, W) expected disparity
    Σ_d d·softmax(cost)_d in units of the D axis."""
    prob = torch.softmax(cost, dim=1)
    d = torch.arange(cost.shape[1], device=cost.device, dtype=prob.dtype).view(1, -1, 1, 1)
    return (prob * d).sum(1, keepdim=True)


class MultiscopicNet(nn.Module):
    """Center–right matching network. See the module docstring for the structure."""

    def __init__(self, preset: str | NetPreset = "small", channels_last: bool = True):
        """preset: a name in PRESETS or a NetPreset. channels_last: run the 3D part in
        channels_last_3d memory format (oneDNN's fast path on CPU: ~2× on this machine's
        training step, same numbers up to float rounding; see benchmarks/bench_network.py)."""
        super().__init__()
        p = get_preset(preset)
        self.preset = p
        self.channels_last = channels_last
        self.features = FeatureExtractor(p)
        c2 = 2 * p.fusion[1]
        c3, n3 = p.conv3d
        self.conv3d = nn.Sequential(
            _conv3d_bn(c2, c3), *[_conv3d_bn(c3, c3) for _ in range(n3 - 1)]
        )
        self.hourglasses = nn.ModuleList(
            Hourglass(c3, p.hourglass_channels, p.hourglass_layers, p.hourglass_up)
            for _ in range(p.n_hourglass)
        )
        self.outputs = nn.ModuleList(
            nn.Sequential(_conv3d_bn(c3, c3), nn.Conv3d(c3, 1, 3, padding=1, bias=False))
            for _ in range(p.n_hourglass)
        )
        n_cost = p.max_disp if p.upsample == "cost" else p.max_disp // 4
        # the uncertainty head: one 3×3 conv over the (D-channel) cost slice stack
        self.uncertainty = nn.Conv2d(n_cost, 1, 3, padding=1)
        self.refinement = (Refinement(p.refine, p.refine_dilations, LOG_SIGMA_LIMIT)
                           if p.refine else None)
        self.guide_stage = (GuideStage(p.refine[-1], p.refine_dilations, LOG_SIGMA_LIMIT)
                            if p.refine and p.guided else None)
        self._init_weights()
        if channels_last:
            for m in (self.conv3d, self.hourglasses, self.outputs):
                m.to(memory_format=torch.channels_last_3d)
        for stage in self._stages():
            stage.channels_last = channels_last

    @property
    def divisor(self) -> int:
        return self.preset.divisor

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d | nn.Conv3d | nn.ConvTranspose3d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d | nn.BatchNorm3d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        # start uncertain-neutral: log σ ≈ 0 everywhere
        nn.init.normal_(self.uncertainty.weight, std=1e-3)
        nn.init.zeros_(self.uncertainty.bias)
        # PyTorch's default (fan-in) init for the residual stacks, and zero heads, so that an
        # untrained refinement passes the coarse maps through unchanged
        for stage in self._stages():
            for m in stage.modules():
                if isinstance(m, nn.Conv2d):
                    m.reset_parameters()
            nn.init.zeros_(stage.head.weight)
            nn.init.zeros_(stage.head.bias)

    def _stages(self) -> list:
        """The refinement stages and the guided stage (online/refine.py)."""
        out = list(self.refinement.stages) if self.refinement is not None else []
        return out + ([self.guide_stage] if self.guide_stage is not None else [])

    @property
    def guided(self) -> bool:
        """Whether the net takes a disparity hint (``forward``'s ``guide``)."""
        return self.guide_stage is not None

    def forward(self, center: Tensor, right: Tensor,
                guide: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """center, right: (B, 3, H, W) in [0, 1], H and W multiples of ``divisor``; guide:
        (B, 2, H, W) hint disparity px and its validity in {0, 1} for the guided stage
        (guided presets; ignored otherwise; None = no hint, the stage is skipped). Returns disparity (B, 1, H, W) in px (≥ 0, ≤ max_disp)
        and log σ (B, 1, H, W)."""
        if center.ndim != 4 or center.shape[1] != 3 or center.shape != right.shape:
            raise ValueError(
                f"expected center and right (B, 3, H, W) of one shape, got "
                f"{tuple(center.shape)} and {tuple(right.shape)}"
            )
        b, _, h, w = center.shape
        k = self.divisor
        if h % k or w % k:
            raise ValueError(f"expected H and W multiples of {k}, got {h}×{w} (pad with match())")
        # ImageNet-like centring; the net sees zero-mean inputs
        x = torch.cat([center, right], 0) * 2.0 - 1.0
        if self.channels_last:
            # NHWC for the 2D convolutions too (oneDNN reorders NCHW input on every call):
            # CPU time of a 256×512 training step 1.47 → 1.33 s, forward 0.17 → 0.15 s
            x = x.contiguous(memory_format=torch.channels_last)
        feats = self.features(x).contiguous()
        fc, fr = feats[:b], feats[b:]
        cost = concat_cost_volume(fc, fr, self.preset.max_disp // 4)
        if self.channels_last:
            cost = cost.contiguous(memory_format=torch.channels_last_3d)
        x = self.conv3d(cost)
        out = None
        for hg, head in zip(self.hourglasses, self.outputs, strict=True):
            x = hg(x)
            o = head(x)
            out = o if out is None else out + o  # Output2 = Output2 + Output1 (table)
        # The regression runs in float32 even under autocast: bf16 keeps 8 mantissa bits, i.e.
        # a soft-argmin near 64 px would be quantised to 0.25–0.5 px.
        with torch.autocast(device_type=out.device.type, enabled=False):
            disp, log_sigma = self._regress(out.float().contiguous(), h, w)
        if self.refinement is not None:
            disp, log_sigma = self.refinement(disp, log_sigma, center, right)
            if disp.shape[-2:] != (h, w):  # one stage: 1/2 → full, bilinearly
                disp = F.interpolate(disp * 2.0, (h, w), mode="bilinear", align_corners=False)
                log_sigma = F.interpolate(log_sigma, (h, w), mode="bilinear", align_corners=False)
        if guide is not None and self.guide_stage is not None:
            disp, log_sigma = self.guide_stage(disp, log_sigma, center, right, guide)
        log_sigma = LOG_SIGMA_LIMIT * torch.tanh(log_sigma / LOG_SIGMA_LIMIT)
        return disp, log_sigma

    def _regress(self, out: Tensor, h: int, w: int) -> tuple[Tensor, Tensor]:
        """(B, 1, D/4, h/4, w/4) matching volume → disparity px and log σ, (B, 1, h, w)."""
        if self.preset.upsample == "cost":
            # the paper: trilinear upsampling of the whole volume, regression at full res
            vol = F.interpolate(
                out, (self.preset.max_disp, h, w), mode="trilinear", align_corners=False
            ).squeeze(1)
            disp = soft_argmin(vol)
            log_sigma = self.uncertainty(vol)
        elif self.refinement is not None:
            # regression at 1/4, in px of the 1/4 image; the refinement takes it from there
            vol = out.squeeze(1)
            return soft_argmin(vol), self.uncertainty(vol)
        else:
            # regression at 1/4: disparity in quarter-px units → ×4 px, then upsample the map
            vol = out.squeeze(1)
            disp = F.interpolate(
                soft_argmin(vol) * 4.0, (h, w), mode="bilinear", align_corners=False
            )
            log_sigma = F.interpolate(
                self.uncertainty(vol), (h, w), mode="bilinear", align_corners=False
            )
        return disp, log_sigma


# ---------------------------------------------------------------------------------------------
# views: one network for every side view

SIDE_VIEWS = ("right", "left", "bottom", "top")


def to_right_frame(x: Tensor, view: str) -> Tensor:
    """Map a (B, C, H, W) tensor of a ``view`` pair into the frame where the side view lies to
    the right: ``left`` mirrors horizontally, ``bottom`` transposes (its displacement runs along
    rows like ``right``'s along columns), ``top`` transposes and mirrors. Self-inverse except
    for ``top`` (see :func:`from_right_frame`)."""
    if view == "right":
        return x
    if view == "left":
        return x.flip(-1)
    if view == "bottom":
        return x.transpose(-1, -2)
    if view == "top":
        return x.transpose(-1, -2).flip(-1)
    raise ValueError(f"expected a side view in {SIDE_VIEWS}, got {view!r}")


def from_right_frame(x: Tensor, view: str) -> Tensor:
    """Inverse of :func:`to_right_frame`."""
    if view == "top":
        return x.flip(-1).transpose(-1, -2)
    return to_right_frame(x, view)


def _divisor(net: nn.Module) -> int:
    return getattr(net, "module", net).divisor  # DDP wraps the net as .module


def pad_to(x: Tensor, k: int) -> tuple[Tensor, tuple[int, int]]:
    """Replicate-pad (B, C, H, W) on the right/bottom to multiples of k; returns the padded
    tensor and the original (H, W)."""
    h, w = x.shape[-2:]
    ph, pw = (-h) % k, (-w) % k
    if ph or pw:
        x = F.pad(x, (0, pw, 0, ph), mode="replicate")
    return x, (h, w)


MAX_UPSCALE = 8


def upscale_factor(width: int, min_width: int | None) -> int:
    """The power of two f ≤ :data:`MAX_UPSCALE` that brings ``width`` px as close to
    ``min_width`` as it gets without passing it (1 when ``min_width`` is None or already met)."""
    f = 1
    while min_width is not None and width * f * 2 <= min_width and f < MAX_UPSCALE:
        f *= 2
    return f


def _upscaled(net: nn.Module, center: Tensor, sides: dict[str, Tensor],
              guides: dict[str, Tensor] | None, f: int) -> dict[str, tuple[Tensor, Tensor]]:
    """match_many on the views upsampled ×f (bilinear; hints nearest, their disparity ×f), the
    maps brought back by f×f means: disparity / f, log σ − log f (σ is in px too)."""
    def up(x: Tensor) -> Tensor:
        return F.interpolate(x, scale_factor=float(f), mode="bilinear", align_corners=False)

    g_up = None
    if guides:
        g_up = {}
        for v, g in guides.items():
            g = F.interpolate(g, scale_factor=float(f), mode="nearest")
            g_up[v] = torch.cat([g[:, :1] * f, g[:, 1:]], 1)
    out = match_many(net, up(center), {v: up(s) for v, s in sides.items()}, g_up)
    return {v: (F.avg_pool2d(d.float(), f) / f, F.avg_pool2d(s.float(), f) - math.log(f))
            for v, (d, s) in out.items()}


def match_many(
    net: nn.Module, center: Tensor, sides: dict[str, Tensor],
    guides: dict[str, Tensor] | None = None, min_width: int | None = None,
) -> dict[str, tuple[Tensor, Tensor]]:
    """Match ``center`` (B, 3, H, W) against several side views in as few forward passes as
    possible: pairs whose right-frame shapes agree (left+right; top+bottom) share one batch.
    guides: view → (B, 2, H, W) hint [disparity px in that pair's units, valid] in the
    center's frame (:func:`online.guide.pair_guides`); a view without one gets no hint.
    min_width: upsample images narrower than this by a power of two first
    (:func:`upscale_factor`) and bring the maps back. The net's features and cost volume are
    sized for the scale it was trained at: the shipped weights (640×480 sim scenes) score
    6.0 px EPE on 160×120 sim pairs and 0.19 px on the same pairs upsampled to 640×480
    (docs/RESULTS.md §3a). None: the images as given.
    Returns view → (disparity (B, 1, H, W) px in that pair's own units, log σ (B, 1, H, W))."""
    if center.ndim != 4 or center.shape[1] != 3:
        raise ValueError(f"expected center (B, 3, H, W), got {tuple(center.shape)}")
    f = upscale_factor(center.shape[-1], min_width)
    if f > 1:
        return _upscaled(net, center, sides, guides, f)
    k = _divisor(net)
    groups: dict[tuple[int, int], list[str]] = {}
    framed: dict[str, tuple[Tensor, Tensor]] = {}
    for view, side in sides.items():
        if side.shape != center.shape:
            raise ValueError(
                f"expected view {view!r} of the center's shape {tuple(center.shape)}, "
                f"got {tuple(side.shape)}"
            )
        c, s = to_right_frame(center, view), to_right_frame(side, view)
        framed[view] = (c, s)
        groups.setdefault(tuple(c.shape[-2:]), []).append(view)
    b = center.shape[0]
    out: dict[str, tuple[Tensor, Tensor]] = {}
    for (h, w), views in groups.items():
        cs = torch.cat([framed[v][0] for v in views], 0)
        ss = torch.cat([framed[v][1] for v in views], 0)
        cs, _ = pad_to(cs, k)
        ss, _ = pad_to(ss, k)
        gs = None
        if guides and any(v in guides for v in views):
            gs = torch.cat([to_right_frame(guides[v], v) if v in guides
                            else center.new_zeros(b, 2, h, w) for v in views], 0)
            gs = F.pad(gs, (0, cs.shape[-1] - w, 0, cs.shape[-2] - h))  # zeros: no hint
        disp, log_sigma = net(cs, ss) if gs is None else net(cs, ss, gs)
        disp, log_sigma = disp[..., :h, :w], log_sigma[..., :h, :w]
        for i, v in enumerate(views):
            sl = slice(i * b, (i + 1) * b)
            out[v] = (from_right_frame(disp[sl], v), from_right_frame(log_sigma[sl], v))
    return out


#: :func:`match_auto`: the share of the net's max disparity that an image's disparities (the
#: 99.5th percentile of a first estimate) may fill once upsampled, and the widest image it
#: upsamples to. Set on the sim alone (exact ground truth, no real image read): the shipped
#: weights' unguided EPE on area-downscaled sim scenes at ×1 / ×2 / ×4 was 0.31 / 0.20 / 0.47 px
#: with disparities to 16 px, 0.33 / 0.18 / 0.18 px to 8 px, and 0.36 / 0.73 px to 31 px: the
#: net is best where disparities reach 25–35 px of its 64 and fails past ~60, so the factor
#: stops at 0.75 × 64 = 48 px. The widest scenes it trained on are 820 px.
AUTO_FILL = 0.75
AUTO_MAX_WIDTH = 1024
AUTO_MAX_UPSCALE = 4


def auto_scale_factor(first: dict[str, tuple[Tensor, Tensor]], width: int, max_disp: int) -> int:
    """The power of two f ≤ :data:`AUTO_MAX_UPSCALE` for :func:`match_auto`: the largest whose
    f × (99.5th percentile of the first estimate's disparities, px, over every side view)
    stays within :data:`AUTO_FILL` × ``max_disp`` and whose f × ``width`` within
    :data:`AUTO_MAX_WIDTH`."""
    d = torch.cat([disp.detach().float().flatten() for disp, _ in first.values()])
    q = float(torch.quantile(d[:1 << 24], 0.995)) if d.numel() else 0.0  # quantile's size limit
    f = 1
    while (f * 2 <= AUTO_MAX_UPSCALE and q * f * 2 <= AUTO_FILL * max_disp
           and width * f * 2 <= AUTO_MAX_WIDTH):
        f *= 2
    return f


def match_auto(net: nn.Module, center: Tensor, sides: dict[str, Tensor],
               guides: dict[str, Tensor] | None = None) -> tuple[dict[str, tuple[Tensor, Tensor]], int]:
    """:func:`match_many` at the scale the scene's disparities suit the net (its own first
    estimate decides, no label): images whose disparities would fill little of the net's
    range are upsampled ×f first (:func:`auto_scale_factor`) and the maps brought back. A
    small-baseline or low-resolution set (disparities of a few px) otherwise falls between the
    coarse cost volume's 4-px slices. Returns (the maps as :func:`match_many`'s, f).

    No command uses it: on the held-out Middlebury triplets it doubled the shipped weights'
    unguided Bad-2 (2.14 → 4.27 %, docs/RESULTS.md §0e) — upsampled, their large low-texture
    planes outgrow the net's receptive field; the sim, textured everywhere, cannot show that."""
    first = match_many(net, center, sides, guides)
    f = auto_scale_factor(first, center.shape[-1], net.preset.max_disp)
    if f == 1:
        return first, 1
    return _upscaled(net, center, sides, guides, f), f


def match(net: nn.Module, center: Tensor, side: Tensor, view: str,
          min_width: int | None = None) -> tuple[Tensor, Tensor]:
    """Disparity and log σ of the center view against ``side`` seen from ``view``.

    center, side: (B, 3, H, W) in [0, 1], any H, W (padded to the net's divisor, cropped back).
    view: "right" (direct), "left" (mirror both, mirror back), "bottom" (transpose: ≈ right),
    "top" (transpose + mirror: ≈ left). Disparity is ≥ 0 px in the pair's own baseline units:
    I_c(u) ≈ I_r(u − D), I_c(u) ≈ I_l(u + D), and along rows for bottom/top. min_width: see
    :func:`match_many`.
    """
    return match_many(net, center, {view: side}, min_width=min_width)[view]


def count_parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


def describe(p: NetPreset) -> str:
    """One line for logs: preset, max disparity, parameter count."""
    n = count_parameters(MultiscopicNet(p))
    return f"{p.name}: max_disp {p.max_disp}, {n / 1e6:.2f} M parameters"


__all__ = [
    "NetPreset",
    "PRESETS",
    "MultiscopicNet",
    "match",
    "match_many",
    "upscale_factor",
    "get_preset",
    "with_max_disp",
    "soft_argmin",
    "concat_cost_volume",
]
