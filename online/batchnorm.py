"""BatchNorm (+ ReLU) for the 3D part's channels_last_3d volumes, with a fast backward.

A channels_last_3d volume (B, C, D, H, W) is, in memory, the (B·D·H·W, C) matrix of its
voxels. PyTorch's batch-norm kernels on that layout (as a 5D tensor, or as the matrix) loop
over C = 8–16 channels with a stride and barely vectorize: in the small preset's training step
the BN backward of the six 8-channel volumes was 109 of the step's 750 ms (bench_network,
bf16, 2 threads). :class:`BatchNorm3dNDHWC` keeps PyTorch's forward (1.5 ms per volume) and
computes the backward on a *wide* view of the same memory, (B·D·H·W / k, k·C) with k·C = 128,
whose column sums vectorize; the k copies of each channel are folded afterwards. It can fuse
the ReLU that follows, so that the mask is applied inside the backward instead of in a pass of
its own (threshold_backward was another 22 ms of the step). On its running statistics (eval
mode with a gradient: the daemon's fine-tuning steps) the normalisation is an affine map,
computed on the same wide view.

Where the native kernels are built (online/native, ``batchnorm.c``) the training-mode forward
and backward run in C instead: two passes each over the bf16 voxels, lane sums in registers,
no float32 copies of the volume (the Python wide-view path below is the fallback).

Same statistics, same running averages, same state dict as ``nn.BatchNorm3d``; the gradients
agree to float rounding (tests/test_learn_network.py).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from online import native

# width of the view the backward reduces over (channels × copies): 128 fp32 lanes = 8 AVX-512
# registers, enough to keep the column sums in registers
_WIDE = 128


def _copies(m: int, c: int) -> int:
    """How many copies k of the C channels the wide (M/k, k·C) view of an (M, C) matrix holds:
    k·C up to ``_WIDE``, M divisible by k."""
    k = max(1, _WIDE // c)
    while m % k:
        k //= 2
    return k


class _BatchNormRows(torch.autograd.Function):
    """Training-mode batch norm of an (M, C) matrix over its rows, optionally followed by a
    ReLU; updates the running statistics in place like ``F.batch_norm``."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Tensor, running_mean: Tensor,
                running_var: Tensor, momentum: float, eps: float, relu: bool) -> Tensor:
        ctx.native = native.batchnorm_applies(x)
        if ctx.native:
            # one statistics pass and one transform (+ ReLU) pass in C (online/native)
            y, mean, invstd, var = native.batchnorm_forward(x, weight, bias, eps, relu)
            running_mean.mul_(1.0 - momentum).add_(mean, alpha=momentum)
            running_var.mul_(1.0 - momentum).add_(var, alpha=momentum)
        else:
            y, mean, invstd = torch.ops.aten.native_batch_norm(
                x, weight, bias, running_mean, running_var, True, momentum, eps)[:3]
            if relu:
                y = y.relu_()
        ctx.relu = relu
        ctx.save_for_backward(x, y if relu else None, weight, mean, invstd)
        return y

    @staticmethod
    def backward(ctx, gy: Tensor):
        x, y, weight, mean, invstd = ctx.saved_tensors
        if ctx.native:
            gx, grad_w, grad_b = native.batchnorm_backward(x, gy, y, weight, mean, invstd)
            return (gx, grad_w if ctx.needs_input_grad[1] else None,
                    grad_b if ctx.needs_input_grad[2] else None, None, None, None, None, None)
        if ctx.relu:
            # ReLU's own backward kernel: 0.3 ms here, masked_fill / where took 6 ms
            gy = torch.ops.aten.threshold_backward(gy, y, 0)
        m, c = x.shape
        k = _copies(m, c)
        xw = x.reshape(m // k, k * c).float()
        gw = gy.reshape(m // k, k * c).float()
        xc = xw - mean.repeat(k)
        sum_g = gw.sum(0).view(k, c).sum(0)
        sum_gx = (gw * xc).sum(0).view(k, c).sum(0)  # Σ g·(x − mean)
        a = invstd * weight  # the module calls this with affine weights only
        # dx = a·(g − Σg/M) − a·invstd²·(x − mean)·Σg(x − mean)/M
        shift = (a * sum_g / m).repeat(k)
        slope = (a * invstd * invstd * sum_gx / m).repeat(k)
        gx = (gw * a.repeat(k)).sub_(shift).sub_(xc.mul_(slope))
        grad_w = sum_gx * invstd if ctx.needs_input_grad[1] else None
        grad_b = sum_g if ctx.needs_input_grad[2] else None
        return gx.view(m, c).to(x.dtype), grad_w, grad_b, None, None, None, None, None


class _AffineRows(torch.autograd.Function):
    """Batch norm of (M, C) rows on the running statistics (+ ReLU), forward and backward in
    the native kernels: the daemon's fine-tuning steps (BatchNorm frozen, weights trained)."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Tensor, running_mean: Tensor,
                running_var: Tensor, eps: float, relu: bool) -> Tensor:
        invstd = torch.rsqrt(running_var.float() + eps)
        scale = weight.detach().float() * invstd
        y = native.affine_forward(x, scale, bias.detach().float() - running_mean * scale, relu)
        ctx.save_for_backward(x, y if relu else None, running_mean, invstd, scale)
        return y

    @staticmethod
    def backward(ctx, gy: Tensor):
        x, y, mean, invstd, scale = ctx.saved_tensors
        gx, grad_w, grad_b = native.affine_backward(x, gy, y, mean, invstd, scale,
                                                    want_input=ctx.needs_input_grad[0])
        return (gx, grad_w if ctx.needs_input_grad[1] else None,
                grad_b if ctx.needs_input_grad[2] else None, None, None, None, None)


class BatchNorm3dNDHWC(nn.BatchNorm3d):
    """BatchNorm3d (optionally + ReLU) that runs a channels_last_3d volume as the
    (N·D·H·W, C) matrix it is in memory (a view, no copy), with the fast backward of this
    module's docstring in training mode. Other layouts take ``nn.BatchNorm3d``'s path.

    relu: apply a ReLU after the normalisation (fused into the backward)."""

    def __init__(self, num_features: int, *args, relu: bool = False, **kwargs):
        super().__init__(num_features, *args, **kwargs)
        self.relu = relu

    def _check_input_dim(self, x: Tensor) -> None:
        if x.dim() not in (2, 5):
            raise ValueError(f"expected a (B, C, D, H, W) volume, got {tuple(x.shape)}")

    def forward(self, x: Tensor) -> Tensor:
        ndhwc = x.dim() == 5 and not x.is_contiguous() and x.is_contiguous(
            memory_format=torch.channels_last_3d)
        if not ndhwc:
            y = super().forward(x)
            return torch.relu_(y) if self.relu else y
        n, c, d, h, w = x.shape
        rows = x.permute(0, 2, 3, 4, 1).reshape(-1, c)
        if self.training and self.track_running_stats and self.affine and torch.is_grad_enabled():
            self.num_batches_tracked.add_(1)
            momentum = (1.0 / float(self.num_batches_tracked) if self.momentum is None
                        else self.momentum)
            y = _BatchNormRows.apply(rows, self.weight, self.bias, self.running_mean,
                                     self.running_var, momentum, self.eps, self.relu)
        elif (not self.training and self.track_running_stats and self.affine
              and torch.is_grad_enabled()):
            # BatchNorm on its running statistics (the daemon's fine-tuning steps) is an affine
            # map; on the wide view its backward is two column sums instead of PyTorch's
            # strided kernel (the fine-tuning step was slower than the training step)
            y = (_AffineRows.apply(rows, self.weight, self.bias, self.running_mean,
                                   self.running_var, self.eps, self.relu)
                 if native.batchnorm_applies(rows) else self._affine_rows(rows))
        else:
            y = super().forward(rows)
            if self.relu:
                y = torch.relu_(y)
        return y.view(n, d, h, w, c).permute(0, 4, 1, 2, 3)

    def _affine_rows(self, rows: Tensor) -> Tensor:
        """(M, C) → weight·(x − running_mean)/√(running_var + eps) + bias (+ ReLU), computed
        on the (M/k, k·C) view in float32 and returned in ``rows``' dtype."""
        m, c = rows.shape
        k = _copies(m, c)
        scale = self.weight * torch.rsqrt(self.running_var + self.eps)
        shift = self.bias - self.running_mean * scale
        y = torch.addcmul(shift.repeat(k), rows.reshape(m // k, k * c), scale.repeat(k))
        y = y.to(rows.dtype).view(m, c)
        return torch.relu_(y) if self.relu else y

    def extra_repr(self) -> str:
        return super().extra_repr() + (", relu=True" if self.relu else "")
