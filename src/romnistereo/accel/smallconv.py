"""The extractor's 3x3 convs at 4 channels (RomniStereo_4) on CPU: the C kernels of ``native/smallconv.c``.

Why. At C = 4 the 17 3x3 layers of the extractor (4 -> 4 channels, dilation 1-4, "same" padding) run on 4
cameras at half resolution (4 x 384x400 at the paper size), and oneDNN's channels-last kernels, which vectorise
over channels, take ~10 ms forward and ~22 ms backward per layer there: far from the arithmetic (0.18 GFLOP) or
the traffic (10 MB in, 10 MB out). The kernels hold two pixels' 4 channels in one AVX2 register (see the C file).

What. :func:`conv3x3` is ``F.conv2d(x, weight, bias, 1, dilation, dilation)`` for those layers, with its gradients
(the input gradient is the same kernel on the flipped, transposed weights; the weight and bias gradients a float64
reduction over threads). :func:`supports` says where it applies: 4 -> 4, 3x3, stride 1, padding = dilation, one
group, float32 CPU input stored channels-last, the kernels built with AVX2 + FMA, and the fast paths and native
kernels on (``ROMNI_FAST_CONV=0`` / ``ROMNI_NATIVE=0`` switch it off). Results equal oneDNN's up to rounding.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from romnistereo.accel import fastconv, native

#: The one channel count the kernels take (in and out).
CHANNELS = 4


def supports(x: Tensor, conv: nn.Conv2d) -> bool:
    """Whether :func:`conv3x3` runs ``conv`` on ``x`` [N, 4, H, W] (channels-last float32 on the CPU)."""
    return (conv.in_channels == CHANNELS and conv.out_channels == CHANNELS and conv.kernel_size == (3, 3)
            and conv.stride == (1, 1) and conv.groups == 1 and conv.dilation[0] == conv.dilation[1]
            and conv.padding == conv.dilation and fastconv.cpu_float32_allowed(x, conv.weight)
            and x.is_contiguous(memory_format=torch.channels_last) and native.smallconv_kernels() is not None)


def _taps(weight: Tensor) -> Tensor:
    """The kernels' weight table [9 taps (ky, kx), 4 in, 4 out] of a conv weight [out, in, 3, 3]."""
    return weight.detach().permute(2, 3, 1, 0).contiguous()


def _forward(kernels: native.SmallConvKernels, x: Tensor, taps: Tensor, bias: Tensor | None, d: int) -> Tensor:
    """The conv of channels-last ``x`` [N, 4, H, W] with the weight table ``taps``; channels-last out."""
    n, _, h, w = x.shape
    out = torch.empty_like(x, memory_format=torch.channels_last)
    b = bias.detach().contiguous() if bias is not None else None

    def part(k: int, parts: int) -> None:
        kernels.forward(x.data_ptr(), taps.data_ptr(), b.data_ptr() if b is not None else None, n, h, w, d,
                        *native.share(n * h, k, parts), out.data_ptr())

    native.run_parts(part, n * h)
    return out


def _weight_grad(kernels: native.SmallConvKernels, x: Tensor, grad: Tensor, d: int) -> tuple[Tensor, Tensor]:
    """(weight gradient [4, 4, 3, 3], bias gradient [4]) of the conv of ``x`` given the output gradient ``grad``."""
    n, c, h, w = x.shape

    def part(k: int, parts: int) -> Tensor:
        sums = torch.zeros(9 * c * c + c, dtype=torch.float64)
        kernels.weight_grad(x.data_ptr(), grad.data_ptr(), n, h, w, d, *native.share(n * h, k, parts),
                            sums.data_ptr())
        return sums

    sums = torch.stack(native.run_parts(part, n * h)).sum(0).to(x.dtype)
    # sums[(t * 4 + i) * 4 + o], t = (ky, kx): [ky, kx, in, out] -> [out, in, ky, kx].
    weight = sums[: 9 * c * c].view(3, 3, c, c).permute(3, 2, 0, 1).contiguous()
    return weight, sums[9 * c * c :].clone()


class _SmallConv3x3(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Tensor | None, dilation: int) -> Tensor:  # noqa: ANN001
        kernels = native.smallconv_kernels()
        ctx.save_for_backward(x, weight)
        ctx.dilation, ctx.has_bias, ctx.kernels = dilation, bias is not None, kernels
        return _forward(kernels, x, _taps(weight), bias, dilation)

    @staticmethod
    def backward(ctx, grad: Tensor):  # noqa: ANN001, ANN205
        x, weight = ctx.saved_tensors
        d, kernels = ctx.dilation, ctx.kernels
        grad = grad.contiguous(memory_format=torch.channels_last)
        grad_x = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            # d(conv)/dx: the same "same" conv of the output gradient with the flipped kernel, channels swapped.
            grad_x = _forward(kernels, grad, _taps(weight.flip(2, 3).transpose(0, 1)), None, d)
        if ctx.needs_input_grad[1] or (ctx.has_bias and ctx.needs_input_grad[2]):
            grad_w, grad_b = _weight_grad(kernels, x, grad, d)
            if not ctx.needs_input_grad[1]:
                grad_w = None
            if not (ctx.has_bias and ctx.needs_input_grad[2]):
                grad_b = None
        return grad_x, grad_w, grad_b, None


def conv3x3(x: Tensor, weight: Tensor, bias: Tensor | None, dilation: int) -> Tensor:
    """``F.conv2d(x, weight, bias, 1, dilation, dilation)`` for x [N, 4, H, W] channels-last and weight
    [4, 4, 3, 3] (where :func:`supports` holds); channels-last [N, 4, H, W] out, differentiable in all three."""
    needs_grad = torch.is_grad_enabled() and (
        x.requires_grad or weight.requires_grad or (bias is not None and bias.requires_grad))
    if needs_grad:
        return _SmallConv3x3.apply(x, weight, bias, dilation)
    return _forward(native.smallconv_kernels(), x, _taps(weight), bias, dilation)
