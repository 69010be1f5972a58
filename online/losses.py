"""The loss terms of the paper, each a pure function with a thin ``nn.Module`` wrapper.

Shapes: images (B, C, H, W) in [0, 1]; disparity and log σ (B, 1, H, W). Every function
returns a scalar (mean over the batch and pixels: the paper writes sums, the mean makes λ
independent of the crop size) and checks its shapes first with "expected …, got …" messages.

- :func:`photometric_loss`: (1 − SSIM) / 2 with a 5×5 box window (L_P of one warped image);
  on CPU a native kernel computes it with its gradient in one pass (online/native).
- :func:`uncertain_l1_loss`: √2/σ · |I_w − I_c| + log σ (L_σ of one warped image), from the
  head's s = log σ: √2 · e^(−s) · |I_w − I_c| + s. Its minimum over σ is at σ = √2·|I_w − I_c|.
- :func:`mutual_loss`: uncertainty-aware mutual supervision between two disparity maps
  (L_M), threshold T_σ on σ, stop-gradient labels.
- :func:`smoothness_loss`: edge-aware smoothness with a discontinuity penalty (L_S). The extra
  K above the 0.5 px threshold is a constant: it raises the value, not the gradient.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from online import native

SSIM_C1 = 0.01**2  # (k1 · L)² with dynamic range L = 1
SSIM_C2 = 0.03**2


def _check_image(name: str, x: Tensor, channels: int | None = None) -> None:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if x.ndim != 4 or (channels is not None and x.shape[1] != channels):
        want = f"(B, {channels}, H, W)" if channels is not None else "(B, C, H, W)"
        raise ValueError(f"{name}: expected {want}, got {tuple(x.shape)}")


def _check_same(a_name: str, a: Tensor, b_name: str, b: Tensor) -> None:
    if a.shape != b.shape:
        raise ValueError(
            f"{b_name}: expected the shape of {a_name} {tuple(a.shape)}, got {tuple(b.shape)}"
        )


def _check_map(name: str, m: Tensor, ref: Tensor) -> None:
    _check_image(name, m, 1)
    want = (ref.shape[0], 1, *ref.shape[2:])
    if tuple(m.shape) != want:
        raise ValueError(f"{name}: expected {want}, got {tuple(m.shape)}")


def _masked_mean(x: Tensor, mask: Tensor | None) -> Tensor:
    if mask is None:
        return x.mean()
    m = mask.to(x.dtype).expand_as(x)
    return (x * m).sum() / m.sum().clamp_min(1.0)


# ---------------------------------------------------------------------------------------------
# SSIM / L_P


def _box_filter(x: Tensor, window: int, pad_mode: str | None = "reflect") -> Tensor:
    """(B, C, H, W) → local means over ``window``×``window``, padded (``pad_mode``: "reflect",
    or "constant" zeros) to keep the size, or not (None: the (H − w + 1, W − w + 1) valid
    part): separable sums of shifted views (w − 1 adds along each axis) on the NCHW maps. A
    depthwise conv needed two NHWC ↔ NCHW copies per call (oneDNN's fast depthwise layout),
    which cost more than the sums; avg_pool2d with a 5×5 window was a third of a CPU training
    step."""
    pad = window // 2
    if pad_mode is None:
        xp = x
        h, w = x.shape[-2] - 2 * pad, x.shape[-1] - 2 * pad
    else:
        xp = F.pad(x, (pad, pad, pad, pad), mode=pad_mode)
        h, w = x.shape[-2:]
    rows = xp[..., 0:w] + xp[..., 1:w + 1] if window > 1 else xp[..., 0:w].clone()
    for i in range(2, window):
        rows += xp[..., i:i + w]
    out = rows[..., 0:h, :] + rows[..., 1:h + 1, :] if window > 1 else rows
    for i in range(2, window):
        out += rows[..., i:i + h, :]
    return out.mul_(1.0 / (window * window))


def _box_filter_adjoint(g: Tensor, window: int) -> Tensor:
    """The adjoint of ``_box_filter(·, window)`` (reflection padding) applied to g (B, C, H,
    W): the box is symmetric, so its transpose is the same box over zero padding, and the
    reflection's transpose folds the padded border back onto the rows and columns it copied."""
    pad = window // 2
    # one zero padding by 2·pad, then the valid box: the size of g padded by pad
    full = _box_filter(F.pad(g, (2 * pad,) * 4), window, pad_mode=None)
    return torch.ops.aten.reflection_pad2d_backward(full, g, [pad, pad, pad, pad])


def _ssim_moments(x: Tensor, y: Tensor, window: int) -> tuple[Tensor, ...]:
    """Box means of x, x², x·y (k·B, C, H, W) and of y, y² (B, C, H, W), viewed (k, B, C, H,
    W) and (1, B, C, H, W) so that y's broadcast over the k blocks of x; and y repeated k
    times (k·B, C, H, W)."""
    c, b = x.shape[1], y.shape[0]
    k = x.shape[0] // b
    y_k = y.repeat(k, 1, 1, 1) if k > 1 else y
    mx, mxx, mxy = _box_filter(torch.cat([x, x * x, x * y_k], 1), window).split(c, 1)
    my, myy = _box_filter(torch.cat([y, y * y], 1), window).split(c, 1)
    mx, mxx, mxy = (t.reshape(k, b, *t.shape[1:]) for t in (mx, mxx, mxy))
    return mx, mxx, mxy, my[None], myy[None], y_k


def _ssim_terms(mx, mxx, mxy, my, myy, c1: float, c2: float) -> tuple[Tensor, ...]:
    """SSIM = n1·n2 / (d1·d2) from the box moments, and its four factors."""
    n1 = 2 * mx * my + c1
    n2 = 2 * (mxy - mx * my) + c2
    d1 = mx * mx + my * my + c1
    d2 = (mxx - mx * mx) + (myy - my * my) + c2
    return n1 * n2 / (d1 * d2), n1, n2, d1, d2


class _SSIMTargetFixed(torch.autograd.Function):
    """SSIM of x against a target y that takes no gradient (the photometric loss's real
    images), with its backward in closed form: ∂S/∂x = Bᵀ(∂S/∂μx) + 2x·Bᵀ(∂S/∂μxx) +
    y·Bᵀ(∂S/∂μxy), B the box filter, one adjoint box filter over the three maps. Autograd's
    backward through the same arithmetic on (k, B, C, H, W) views, the splits and the layout
    conversions was most of the full-resolution loss level's cost."""

    @staticmethod
    def forward(ctx, x: Tensor, y: Tensor, window: int, c1: float, c2: float) -> Tensor:
        mx, mxx, mxy, my, myy, y_k = _ssim_moments(x, y, window)
        s, n1, n2, d1, d2 = _ssim_terms(mx, mxx, mxy, my, myy, c1, c2)
        inv = 1.0 / (d1 * d2)
        # the partial derivatives of S with respect to the three moments of x
        ds_mxy = 2 * n1 * inv
        ds_mxx = -s / d2
        ds_mx = 2 * my * (n2 - n1) * inv - 2 * mx * s * (1.0 / d1 - 1.0 / d2)
        shape = x.shape
        ctx.window = window
        ctx.save_for_backward(x, y_k, *(t.reshape(shape) for t in (ds_mx, ds_mxx, ds_mxy)))
        return s.reshape(shape)

    @staticmethod
    def backward(ctx, g: Tensor):
        x, y_k, ds_mx, ds_mxx, ds_mxy = ctx.saved_tensors
        c = x.shape[1]
        t_mx, t_mxx, t_mxy = _box_filter_adjoint(
            torch.cat([g * ds_mx, g * ds_mxx, g * ds_mxy], 1), ctx.window).split(c, 1)
        return t_mx + 2 * x * t_mxx + y_k * t_mxy, None, None, None, None


def _check_ssim_args(x: Tensor, y: Tensor, window: int) -> None:
    _check_image("x", x)
    _check_image("y", y)
    if x.shape[1:] != y.shape[1:] or x.shape[0] % y.shape[0]:
        raise ValueError(f"y: expected the shape of x {tuple(x.shape)} (or a batch that divides "
                         f"it), got {tuple(y.shape)}")
    if window < 1 or window % 2 == 0:
        raise ValueError(f"window: expected an odd size ≥ 1, got {window}")
    pad = window // 2
    if min(x.shape[-2:]) <= pad:
        raise ValueError(f"x: expected H, W > {pad} for a {window}×{window} window, got {tuple(x.shape)}")


def ssim(x: Tensor, y: Tensor, window: int = 5, c1: float = SSIM_C1, c2: float = SSIM_C2) -> Tensor:
    """Per-pixel SSIM (B, C, H, W) of two images, box window ``window``×``window`` (odd),
    reflection padding so the map keeps the input size.

    ``y`` may hold a fraction of ``x``'s batch: x (k·B, C, H, W) against y (B, C, H, W) compares
    every block of B images of x with y (several warps of one target in one call; y's moments
    are filtered once). Where x takes a gradient and y none (the loss's target images), the
    backward is the closed form of :class:`_SSIMTargetFixed`."""
    _check_ssim_args(x, y, window)
    if torch.is_grad_enabled() and x.requires_grad and not y.requires_grad:
        return _SSIMTargetFixed.apply(x, y, window, c1, c2)
    # no gradient wanted (evaluations, the collapse guard's held-back loss) or one into y:
    # the plain arithmetic, without the closed form's partial derivatives
    mx, mxx, mxy, my, myy, _ = _ssim_moments(x, y, window)
    return _ssim_terms(mx, mxx, mxy, my, myy, c1, c2)[0].reshape(x.shape)


def photometric_loss(warped: Tensor, target: Tensor, window: int = 5,
                     mask: Tensor | None = None) -> Tensor:
    """L_P = mean of (1 − SSIM(warped, target)) / 2, clamped to [0, 1] per pixel.
    warped, target: (B, C, H, W) (or warped (k·B, C, H, W): k warps of one target, see
    :func:`ssim`); mask: optional (B, 1, H, W) bool of pixels to count (warped's B)."""
    _check_image("warped", warped)
    if (target.ndim != 4 or target.shape[1:] != warped.shape[1:] or target.shape[0] == 0
            or warped.shape[0] % target.shape[0]):
        _check_same("warped", warped, "target", target)
    if mask is not None:
        _check_map("mask", mask, warped)
    elif _native_photometric_applies(warped, target, window):
        return _PhotometricNative.apply(warped, target, window)
    loss = ((1.0 - ssim(warped, target, window)) / 2.0).clamp(0.0, 1.0)
    return _masked_mean(loss, mask)


def _native_photometric_applies(warped: Tensor, target: Tensor, window: int) -> bool:
    """Whether :class:`_PhotometricNative` computes this loss: float32 CPU maps, a target
    that takes no gradient, and the kernel built (online/native)."""
    if not (warped.device.type == target.device.type == "cpu" and window <= native.MAX_WINDOW
            and warped.dtype == target.dtype == torch.float32 and not target.requires_grad):
        return False
    _check_ssim_args(warped, target, window)
    return native.photometric_kernel() is not None


class _PhotometricNative(torch.autograd.Function):
    """L_P (no mask) and its gradient in one native pass (online/native/photometric.c): the
    forward computes dL/dx with the value, the backward scales it by the incoming gradient."""

    @staticmethod
    def forward(ctx, warped: Tensor, target: Tensor, window: int) -> Tensor:
        loss, grad = native.photometric(warped, target, window, SSIM_C1, SSIM_C2,
                                        want_grad=ctx.needs_input_grad[0])
        ctx.save_for_backward(grad if grad is not None else loss.new_zeros(()))
        return loss

    @staticmethod
    def backward(ctx, g: Tensor):
        (grad,) = ctx.saved_tensors
        # not in place: with retain_graph a second backward must see the saved gradient as is
        return grad * g, None, None


# ---------------------------------------------------------------------------------------------
# L_σ


def uncertain_l1_loss(warped: Tensor, target: Tensor, log_sigma: Tensor,
                      mask: Tensor | None = None) -> Tensor:
    """L_σ = mean of √2 · e^(−s) · |warped − target| + s, s = log σ (B, 1, H, W); the residual
    is averaged over colour channels first (one σ per pixel)."""
    _check_image("warped", warped)
    _check_same("warped", warped, "target", target)
    _check_map("log_sigma", log_sigma, warped)
    if mask is not None:
        _check_map("mask", mask, warped)
    resid = (warped - target).abs().mean(1, keepdim=True)
    loss = math.sqrt(2.0) * torch.exp(-log_sigma) * resid + log_sigma
    return _masked_mean(loss, mask)


# ---------------------------------------------------------------------------------------------
# L_M


def _uncertain(log_sigma: Tensor, t_sigma: float | Tensor) -> Tensor:
    """(B, 1, H, W) bool σ ≥ T_σ; T_σ a float or a tensor broadcastable to log σ (e.g. a
    per-sample (B, 1, 1, 1) threshold). No gradient."""
    log_t = math.log(t_sigma) if not isinstance(t_sigma, Tensor) else torch.log(t_sigma)
    return (log_sigma >= log_t).detach()


def mutual_gate_fractions(log_sigma_a: Tensor, log_sigma_b: Tensor,
                          t_sigma_a: float | Tensor = math.e,
                          t_sigma_b: float | Tensor | None = None) -> dict[str, Tensor]:
    """How often each branch of :func:`mutual_loss`'s gate fires: fractions of pixels where
    both maps are confident ("both"), exactly one is ("one": one map learns from the other),
    none is ("none": no term). 0-d tensors that sum to 1."""
    ua = _uncertain(log_sigma_a, t_sigma_a)
    ub = _uncertain(log_sigma_b, t_sigma_a if t_sigma_b is None else t_sigma_b)
    f = lambda m: m.float().mean()  # noqa: E731
    return {"both": f(~ua & ~ub), "one": f(ua ^ ub), "none": f(ua & ub)}


def mutual_loss(disp_a: Tensor, log_sigma_a: Tensor, disp_b: Tensor, log_sigma_b: Tensor,
                t_sigma: float | Tensor = math.e, t_sigma_b: float | Tensor | None = None,
                uncertainty_aware: bool = True) -> Tensor:
    """Mutual supervision between two disparity maps of the center view, in the same units.

    With σ = e^s and threshold T_σ (``t_sigma``; ``t_sigma_b`` for map b where it differs,
    e.g. per-map percentile thresholds; floats or tensors broadcastable to the maps), per pixel:
      both confident (σ_a, σ_b < T_σ)   → |D_a − D_b|
      a uncertain, b confident          → |D_a − sg(D_b)|   (b's map is a fixed label)
      b uncertain, a confident          → |D_b − sg(D_a)|
      both uncertain                    → 0
    ``uncertainty_aware=False`` is the ablation "w/o uncertainty": |D_a − D_b| everywhere.
    The mean runs over all pixels (pixels without a term count as 0).
    """
    _check_image("disp_a", disp_a, 1)
    for name, t in (("log_sigma_a", log_sigma_a), ("disp_b", disp_b), ("log_sigma_b", log_sigma_b)):
        _check_map(name, t, disp_a)
    if not uncertainty_aware:
        return (disp_a - disp_b).abs().mean()
    ua = _uncertain(log_sigma_a, t_sigma)
    ub = _uncertain(log_sigma_b, t_sigma if t_sigma_b is None else t_sigma_b)
    both = ~ua & ~ub
    a_learns = ua & ~ub
    b_learns = ub & ~ua
    zero = torch.zeros((), dtype=disp_a.dtype, device=disp_a.device)
    loss = torch.where(both, (disp_a - disp_b).abs(), zero)
    loss = loss + torch.where(a_learns, (disp_a - disp_b.detach()).abs(), zero)
    loss = loss + torch.where(b_learns, (disp_b - disp_a.detach()).abs(), zero)
    return loss.mean()


# ---------------------------------------------------------------------------------------------
# L_S


def smoothness_loss(disp: Tensor, image: Tensor, k: float = 10.0, threshold: float = 0.5,
                    gamma: float = 10.0) -> Tensor:
    """L_S of one disparity map: mean f_x(D)·e^(−γ|∂x I|) + mean f_y(D)·e^(−γ|∂y I|) with
    f(D) = |∂D| + K·[|∂D| > threshold]; |∂I| is the mean absolute colour difference.
    disp: (B, 1, H, W) px; image: (B, C, H, W) the reference (center) image."""
    _check_image("image", image)
    _check_map("disp", disp, image)
    dx = (disp[..., :, 1:] - disp[..., :, :-1]).abs()
    dy = (disp[..., 1:, :] - disp[..., :-1, :]).abs()
    ix = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(1, keepdim=True)
    iy = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1, keepdim=True)

    def f(d: Tensor) -> Tensor:
        return d + k * (d > threshold).to(d.dtype)

    return (f(dx) * torch.exp(-gamma * ix)).mean() + (f(dy) * torch.exp(-gamma * iy)).mean()


# ---------------------------------------------------------------------------------------------
# module wrappers


class SSIMLoss(nn.Module):
    """Module form of :func:`photometric_loss`."""

    def __init__(self, window: int = 5):
        super().__init__()
        self.window = window

    def forward(self, warped: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
        return photometric_loss(warped, target, self.window, mask)


class UncertainL1Loss(nn.Module):
    """Module form of :func:`uncertain_l1_loss`."""

    def forward(self, warped: Tensor, target: Tensor, log_sigma: Tensor,
                mask: Tensor | None = None) -> Tensor:
        return uncertain_l1_loss(warped, target, log_sigma, mask)


class MutualLoss(nn.Module):
    """Module form of :func:`mutual_loss`."""

    def __init__(self, t_sigma: float = math.e, uncertainty_aware: bool = True):
        super().__init__()
        self.t_sigma = t_sigma
        self.uncertainty_aware = uncertainty_aware

    def forward(self, disp_a: Tensor, log_sigma_a: Tensor, disp_b: Tensor,
                log_sigma_b: Tensor) -> Tensor:
        return mutual_loss(disp_a, log_sigma_a, disp_b, log_sigma_b, self.t_sigma,
                           uncertainty_aware=self.uncertainty_aware)


class SmoothnessLoss(nn.Module):
    """Module form of :func:`smoothness_loss`."""

    def __init__(self, k: float = 10.0, threshold: float = 0.5, gamma: float = 10.0):
        super().__init__()
        self.k, self.threshold, self.gamma = k, threshold, gamma

    def forward(self, disp: Tensor, image: Tensor) -> Tensor:
        return smoothness_loss(disp, image, self.k, self.threshold, self.gamma)
