"""Edge-aware residual refinement: sub-pixel disparity and a structured log σ at 1/2 and full
resolution, from a coarse (1/4) estimate, guided by the center image.

The coarse cost volume of the ``small`` preset has one disparity slice per 4 px; its
soft-argmin, upsampled, is blurred across depth edges and carries no sub-pixel detail. Each
refinement stage (StereoNet, Khamis et al. ECCV 2018; the warped right image as a match cue as
in HITNet, Tankovich et al. CVPR 2021) doubles the resolution of the maps and predicts a
residual from what a matcher can see at that scale:

    input  = [ D / D_norm,  s / S_LIMIT,  I_c,  I_r(u − D),  |I_c − I_r(u − D)| ]   (11 ch)
    with a guide G of density g (guided stages), first D ← D + (G − D)·g, then 13 channels:
           [ ... as above,  (G − D)·g / D_norm,  g ]
    output = D + ΔD (≥ 0),  s + Δs

The guide (the guided stage, :class:`GuideStage`, after the others at full resolution) is a
sparse disparity hint and its density: the multiscopic SGBM proxy (online/proxy.py,
online/guide.py) — the pixels where the two side pairs' classical matches agree, or where one
pair sees what the other cannot. The coarse cost volume smears depth edges over up to 16 px
(its hourglasses run at 1/16 resolution) and the photometric loss cannot pull them back where
the background is hidden; the proxy has them to a pixel. The hint takes the estimate's place
where it is valid; in its holes the estimate is re-anchored to the hints around them
(:func:`anchor_offset`); the stage's residual then works on the seams and on wrong hints,
which it can see in the photometric error. Training drops the hint in random tiles
(online/trainer.py) so that the stage learns to fill holes.

A dilated residual conv stack (receptive field ≈ 2·Σ dilations + 3 px) sees the image edges
(where D may jump) and the local photometric error of the current D (which says which way to
move it). The head starts at zero, so an untrained stage passes its input through.

Shapes: disparity and log σ (B, 1, h, w) px of the level's own resolution; images
(B, 3, H, W) in [0, 1] at full resolution (pooled here to the level).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from online.warp import sample_shifted

# Inputs are brought to order 1: disparities are divided by this (px at the level).
DISP_NORM = 16.0


class _DilatedBlock(nn.Module):
    """conv3×3 (dilated) → LeakyReLU → conv3×3, added to the input. No normalisation: the
    stage runs at batch 1 online, where BatchNorm statistics are noise."""

    def __init__(self, ch: int, dilation: int):
        super().__init__()
        self.a = nn.Conv2d(ch, ch, 3, padding=dilation, dilation=dilation)
        self.b = nn.Conv2d(ch, ch, 3, padding=1)
        # The dilated conv on NCHW input: oneDNN's AVX-512 bf16 weight gradient of a dilated
        # conv on NHWC input is garbage for some channel counts (online/numerics.py, which
        # sets this where its probe finds the kernel broken). Off: ~25 % of a step on AMX.
        self.nchw = False

    def forward(self, x: Tensor) -> Tensor:
        if self.nchw:
            a = self.a(x.contiguous()).contiguous(memory_format=torch.channels_last)
        else:
            a = self.a(x)
        # in place: neither a conv's nor an add's backward needs its output, and the two
        # allocations per block were ~10 % of its forward + backward at full resolution
        return F.leaky_relu_(x + self.b(F.leaky_relu_(a, 0.2)), 0.2)


class RefineStage(nn.Module):
    """One refinement stage at a fixed resolution (see the module docstring)."""

    IN_CHANNELS = 11
    GUIDE_CHANNELS = 2
    hole_fill = False  # holes from the row fill (GuideStage's switch); unguided stages: never
    #: cap a hole with no valid hint on one side of its row (the image-border strip) as well;
    #: False caps interior holes only (benchmarks/guided_bound.py measures both; RESULTS §0f)
    cap_border_holes = True

    def __init__(self, ch: int, dilations: tuple[int, ...], log_sigma_limit: float,
                 guided: bool = False, anchor_sigma: float = 0.0,
                 hole_cap_px: float | None = None):
        super().__init__()
        self.limit = log_sigma_limit
        self.guided = guided
        self.anchor_sigma = anchor_sigma
        self.hole_cap_px = hole_cap_px
        # channels_last (NHWC) activations: oneDNN's convolutions on CPU take NCHW input by
        # reordering it on every call; at full resolution those copies were a fifth of the
        # stage's time. Measured on a 256×512 three-view training step (bf16, one thread):
        # CPU time 1.77 → 1.47 s, forward 0.25 → 0.17 s. Same numbers up to float rounding.
        self.channels_last = True
        self.stem = nn.Conv2d(self.IN_CHANNELS + (self.GUIDE_CHANNELS if guided else 0), ch, 3,
                              padding=1)
        self.blocks = nn.Sequential(*[_DilatedBlock(ch, d) for d in dilations])
        self.head = nn.Conv2d(ch, 2, 3, padding=1)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(self, disp: Tensor, log_sigma: Tensor, center: Tensor,
                right: Tensor, guide: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """disp, log_sigma: (B, 1, h, w) at this level; center, right: (B, 3, h, w) images at
        this level; guide: (B, 2, h, w) hint disparity (px at this level) and its density in
        [0, 1] (guided stages; None = no hint). Returns the refined (disp ≥ 0, log σ)."""
        if self.guided and guide is None:
            guide = disp.new_zeros(disp.shape[0], 2, *disp.shape[-2:])
        if self.guided and self.hole_fill:
            # holes from the row fill, not from the net (GuideStage): the stage starts at the
            # no-network baseline everywhere and its residual works on top of it; "moved" is 0
            # (the hint moved nothing), and the net's disparity is not an input at all
            valid = guide[:, 1:]
            disp = torch.where(valid > 0.5, guide[:, :1], row_fill(guide[:, :1], valid > 0.5))
            moved = (guide[:, :1] - disp) * valid
        elif self.guided:
            # the hint takes the estimate's place where it is valid (soft where the pooled
            # density is), and the stage sees where and by how much it moved the estimate:
            # it then has the edges to a pixel where the proxy has them, and learns to fill
            # its holes and to undo its rare wrong matches from the photometric error
            valid = guide[:, 1:]
            moved = (guide[:, :1] - disp) * valid
            if self.anchor_sigma > 0:
                # in the hint's holes, the net's map re-anchored to the hints around them
                disp = disp + (1.0 - valid) * anchor_offset(moved, valid, self.anchor_sigma)
                moved = (guide[:, :1] - disp) * valid
            if self.hole_cap_px is not None:
                # a hole is no nearer than its row's background (see background_fill)
                cap = background_fill(guide[:, :1], valid > 0.5,
                                      both_sides=not self.cap_border_holes) + self.hole_cap_px
                disp = torch.where(valid > 0.5, disp, torch.minimum(disp, cap))
            disp = disp + moved
        warped = sample_shifted(right, -disp)
        parts = [disp / DISP_NORM, log_sigma / self.limit, center * 2.0 - 1.0,
                 warped * 2.0 - 1.0, (center - warped).abs()]
        if self.guided:
            parts += [moved / DISP_NORM, valid]
        x = torch.cat(parts, 1)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        res = self.head(self.blocks(F.leaky_relu_(self.stem(x), 0.2))).contiguous()
        return F.relu(disp + res[:, :1]), log_sigma + res[:, 1:]


def gaussian_blur(x: Tensor, sigma: float) -> Tensor:
    """(B, 1, H, W) blurred by a separable Gaussian of ``sigma`` px (±3σ), zero outside."""
    r = max(1, int(3.0 * sigma + 0.5))
    t = torch.arange(-r, r + 1, dtype=x.dtype, device=x.device)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    k = k / k.sum()
    x = F.conv2d(x, k.view(1, 1, 1, -1), padding=(0, r))
    return F.conv2d(x, k.view(1, 1, -1, 1), padding=(r, 0))


def anchor_offset(moved: Tensor, valid: Tensor, sigma: float, min_density: float = 0.02) -> Tensor:
    """The hints' local correction of the net, spread into their holes: the normalised
    convolution Gσ * ((G − D)·g) / Gσ * g (B, 1, H, W) px, 0 where fewer than
    ``min_density`` hints are near. The net's map keeps its shape in a hole (the proxy has no
    value there: a textureless wall, an occlusion), and takes the proxy's level around it.
    Measured on the Middlebury triplets with the step-5400 weights, the proxy where kept and
    the net elsewhere: Bad-2 1.85 % → 1.47 % at σ 4–8 px (SGBM 1.55 %); ideal sim 1.44 →
    1.5 %; hard sim 40.8 → 40.4 %."""
    num = gaussian_blur(moved, sigma)
    den = gaussian_blur(valid, sigma)
    return torch.where(den > min_density, num / den.clamp_min(1e-6), torch.zeros_like(num))


def background_fill(values: Tensor, valid: Tensor, both_sides: bool = False) -> Tensor:
    """(B, 1, H, W): at each pixel the smaller of the nearest valid values to its left and to
    its right on its row (``online.sgbm.fill_invalid``'s background fill, as the KITTI devkit
    fills sparse maps), the value itself where valid, +inf where the row has none on either
    side (``both_sides``: +inf where it has none on one side, a hole open to the image's
    border). values: (B, 1, H, W) px; valid: (B, 1, H, W) bool. No gradient.

    Why the guided stage caps its holes with it: most holes of the proxy at a depth edge are
    occlusions — background hidden in a side view — and the net's map, blurred across the
    edge, bleeds the foreground into them. Measured with the step-5400 weights, the holes
    capped at this fill + 1 px: Middlebury Bad-2 1.06 → 0.91 % (tsukuba 4.81 → 3.77 %, SGBM
    4.25), ideal sim 0.89 → 0.61 %, hard sim 28.7 → 23.0 %, KITTI 10.4 → 9.8 %."""
    values, valid = values.detach(), valid.detach()
    w = values.shape[-1]
    cols = torch.arange(w, device=values.device).expand_as(values)

    def nearest(v: Tensor, ok: Tensor, c: Tensor) -> Tensor:  # the last valid at or before u
        idx = torch.where(ok, c, torch.full_like(c, -1)).cummax(-1).values
        out = v.gather(-1, idx.clamp_min(0))
        return torch.where(idx >= 0, out, torch.full_like(out, float("inf")))

    left = nearest(values, valid, cols)
    right = nearest(values.flip(-1), valid.flip(-1), cols).flip(-1)
    if both_sides:
        open_end = torch.isinf(left) | torch.isinf(right)
        return torch.where(open_end, torch.full_like(left, float("inf")), torch.minimum(left, right))
    return torch.minimum(left, right)


def row_fill(values: Tensor, valid: Tensor) -> Tensor:
    """(B, 1, H, W) finite: :func:`background_fill`, then rows with no valid pixel take the
    same fill down their column, then 0 where an image has none: the no-network baseline's
    hole fill (``online.baseline.fill_holes`` is this on one map). No gradient."""
    rows = background_fill(values, valid)
    full = torch.isfinite(rows)
    if not bool(full.all()):
        cols = background_fill(torch.where(full, rows, 0.0).transpose(-1, -2),
                               full.transpose(-1, -2)).transpose(-1, -2)
        rows = torch.where(full, rows, cols)
    return torch.where(torch.isfinite(rows), rows, torch.zeros_like(rows))


def upsample2(disp: Tensor, log_sigma: Tensor) -> tuple[Tensor, Tensor]:
    """×2 bilinear upsampling of (B, 1, h, w) maps; disparity values are doubled (px of the
    finer level). ``align_corners=False`` keeps pixel centres where they belong at every
    level (``True`` would shift the map by up to half a pixel at the borders)."""
    up = F.interpolate(torch.cat([disp * 2.0, log_sigma], 1), scale_factor=2.0,
                       mode="bilinear", align_corners=False)
    return up[:, :1], up[:, 1:]


class Refinement(nn.Module):
    """Stages that double the resolution of (B, 1, h, w) coarse maps each: n stages give
    (B, 1, 2^n·h, 2^n·w), at most the images' (B, 3, H, W) size.

    channels: one entry per stage, coarsest first; dilations: the stack of every stage.
    """

    def __init__(self, channels: tuple[int, ...], dilations: tuple[int, ...],
                 log_sigma_limit: float):
        super().__init__()
        self.stages = nn.ModuleList(RefineStage(c, dilations, log_sigma_limit) for c in channels)

    @property
    def factor(self) -> int:
        """Resolution ratio between the input maps and the output (2 per stage)."""
        return 2 ** len(self.stages)

    def forward(self, disp: Tensor, log_sigma: Tensor, center: Tensor,
                right: Tensor) -> tuple[Tensor, Tensor]:
        for stage in self.stages:
            disp, log_sigma = upsample2(disp, log_sigma)
            k = center.shape[-1] // disp.shape[-1]  # the level's pooling factor
            c = F.avg_pool2d(center, k) if k > 1 else center
            r = F.avg_pool2d(right, k) if k > 1 else right
            disp, log_sigma = stage(disp, log_sigma, c, r)
        return disp, log_sigma


class GuideStage(RefineStage):
    """The guided stage (module docstring) at full resolution, after the refinement stages:
    it takes the unguided net's maps and the hint and returns the guided maps. Without a hint
    the net skips it, so its unguided output is the refinement's, bit for bit.

    In the hint's holes the net's map is first re-anchored to the hints around them
    (:func:`anchor_offset`, σ = ``anchor_sigma`` px), then capped at the row's background
    fill of the hint + ``hole_cap_px`` (:func:`background_fill`; None = no cap). Weights
    written before the stage existed load with the stage as it was built (its head zero): the
    guided output is then the hint where it is valid and the re-anchored, capped net
    elsewhere.

    The switch ``hole_fill`` (issue 22, item 5) starts the holes from the row fill of the hint
    instead (:func:`row_fill`, the no-network baseline's fill) and ignores the net's disparity:
    the stage's residual then works on top of the baseline, and with a zero head the guided
    output *is* the baseline (proxy + row fill). On held-out KITTI the net's own map in the
    holes was far behind the fill (docs/RESULTS.md §0a), and a stage trained on the sim, where
    the net is good, would learn to lean on a map that is bad on real images. The switch is a
    persistent buffer, so weights trained with it carry it; weights written before it load
    with it off (the stage as it was)."""

    def __init__(self, ch: int, dilations: tuple[int, ...], log_sigma_limit: float,
                 anchor_sigma: float = 6.0, hole_cap_px: float | None = 1.0):
        super().__init__(ch, dilations, log_sigma_limit, guided=True, anchor_sigma=anchor_sigma,
                         hole_cap_px=hole_cap_px)
        self.register_buffer("hole_fill_flag", torch.zeros((), dtype=torch.bool))

    @property
    def hole_fill(self) -> bool:
        return bool(self.hole_fill_flag)

    @hole_fill.setter
    def hole_fill(self, on: bool) -> None:
        self.hole_fill_flag.fill_(bool(on))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        own = {prefix + k: v for k, v in self.state_dict().items()}
        if not any(k in state_dict for k in own):  # an unguided checkpoint
            state_dict.update({k: v.detach().clone() for k, v in own.items()})
        # weights from before the switch: off, the stage as it was built
        state_dict.setdefault(prefix + "hole_fill_flag", torch.zeros((), dtype=torch.bool))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
