"""Training-mode BatchNorm for channels-last feature maps with few channels (the extractor's, CPU).

Why. With 4-16 channels oneDNN's channels-last convs run forward + backward faster than NCHW ones on CPU, but
PyTorch's channels-last BatchNorm kernels vectorise over the channels, so with 4 of them they run several times
slower than the NCHW kernels (BENCHMARKS.md, "Kernel measurements"). Here the per-channel sums and scalings run
on a view of the [N, H, W, C] memory as rows of ``k * C`` values (k pixels), with the per-channel vectors tiled k
times: every pass is then a plain vectorised pass over contiguous memory.

Same statistics as ``nn.BatchNorm2d`` in training (biased variance to normalise, unbiased for the running
variance, the module's momentum or cumulative average); the variance is computed from centred values (two passes),
not as E[x^2] - mean^2.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


#: Pixels per row of the tiled view (at most): 16 pixels x 4 channels = 64 floats a row.
MAX_TILE_PIXELS = 16


def supports(x: Tensor, bn: nn.Module) -> bool:
    """Whether :func:`batch_norm` applies: a BatchNorm2d in training mode with affine parameters and running
    statistics, and a float32 CPU input [N, C, H, W] stored channels-last (and not also NCHW-contiguous)."""
    return (isinstance(bn, nn.BatchNorm2d) and bn.training and bn.affine and bn.track_running_stats
            and x.device.type == "cpu" and x.dtype == torch.float32 and x.dim() == 4
            and x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous())


def _tile_pixels(pixels: int) -> int:
    k = MAX_TILE_PIXELS
    while pixels % k:
        k //= 2
    return k


def _normalise(x: Tensor, scale: Tensor, shift: Tensor, k: int, relu: bool) -> Tensor:
    """scale * x + shift per channel (then ReLU) on the tiled view of the channels-last ``x``; channels-last out."""
    n, c, h, w = x.shape
    out = torch.addcmul(shift.repeat(k), x.permute(0, 2, 3, 1).reshape(-1, k * c), scale.repeat(k))
    if relu:
        out.relu_()
    return out.view(n, h, w, c).permute(0, 3, 1, 2)


class _TiledBatchNorm(torch.autograd.Function):
    """BatchNorm (then, with ``relu``, a ReLU) of a channels-last x; keeps x, the statistics and, with ``relu``,
    the output (the ReLU's backward reads it)."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Tensor, eps: float,  # noqa: ANN001
                relu: bool) -> tuple[Tensor, Tensor, Tensor]:
        n, c, h, w = x.shape
        pixels = n * h * w
        k = _tile_pixels(pixels)
        flat = x.permute(0, 2, 3, 1).reshape(-1, k * c)  # a view of the channels-last memory

        def fold(row: Tensor) -> Tensor:  # [k*C] column sums -> [C] per-channel sums
            return row.view(k, c).sum(0)

        mean = fold(flat.sum(0)) / pixels
        centred = flat - mean.repeat(k)
        var = fold(centred.mul_(centred).sum(0)) / pixels
        del centred
        invstd = torch.rsqrt(var + eps)
        scale = weight * invstd
        shift = bias - mean * scale
        out = _normalise(x, scale, shift, k, relu)
        ctx.save_for_backward(x, weight, mean, invstd, out if relu else None)
        ctx.k = k
        ctx.mark_non_differentiable(mean, var)
        return out, mean, var

    @staticmethod
    def backward(ctx, grad: Tensor, *_stat_grads: Tensor):  # noqa: ANN001, ANN205
        x, weight, mean, invstd, out = ctx.saved_tensors
        n, c, h, w = x.shape
        pixels, k = n * h * w, ctx.k
        if out is not None:
            grad = torch.ops.aten.threshold_backward(grad, out, 0)
        flat = x.permute(0, 2, 3, 1).reshape(-1, k * c)
        g = grad.contiguous(memory_format=torch.channels_last).permute(0, 2, 3, 1).reshape(-1, k * c)
        sum_g = g.sum(0).view(k, c).sum(0)
        sum_gx = (g * flat).sum(0).view(k, c).sum(0)
        g_weight = invstd * (sum_gx - mean * sum_g)  # sum of grad * xhat
        # dx = a g + b x + c, the BatchNorm input gradient with xhat = (x - mean) invstd expanded.
        a = weight * invstd
        b = -a * invstd * g_weight / pixels
        c0 = -a * sum_g / pixels - b * mean
        dx = torch.addcmul(c0.repeat(k), g, a.repeat(k)).addcmul_(flat, b.repeat(k))
        return dx.view(n, h, w, c).permute(0, 3, 1, 2), g_weight, sum_g, None, None


def batch_norm(x: Tensor, bn: nn.BatchNorm2d, relu: bool = False) -> Tensor:
    """``bn(x)`` (then, with ``relu``, a ReLU) in training mode for a channels-last ``x`` [N, C, H, W] (see
    :func:`supports`): the normalised output (channels-last), and ``bn``'s running statistics updated as
    ``nn.BatchNorm2d`` does."""
    if bn.num_batches_tracked is not None:
        bn.num_batches_tracked.add_(1)
    factor = bn.momentum if bn.momentum is not None else 1.0 / float(bn.num_batches_tracked)
    out, mean, var = _TiledBatchNorm.apply(x, bn.weight, bn.bias, bn.eps, relu)
    pixels = x.numel() // x.shape[1]
    with torch.no_grad():
        bn.running_mean.mul_(1 - factor).add_(mean, alpha=factor)
        bn.running_var.mul_(1 - factor).add_(var * (pixels / max(pixels - 1, 1)), alpha=factor)
    return out
