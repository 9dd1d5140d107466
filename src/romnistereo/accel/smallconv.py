"""The extractor's 3x3 convs at 4 channels (RomniStereo_4) on CPU: the C kernels of ``native/smallconv.c``.

Why. At C = 4 the 17 3x3 layers of the extractor (4 -> 4 channels, dilation 1-4, "same" padding) run on 4
cameras at half resolution (4 x 384x400 at the paper size), and oneDNN's channels-last kernels, which vectorise
over channels, run far slower there than the arithmetic (0.18 GFLOP a layer) or the traffic (10 MB in, 10 MB out)
would allow (BENCHMARKS.md, "Kernel measurements"). The kernels hold two pixels' 4 channels in one AVX2 register
(see the C file).

What. :func:`conv3x3` is ``F.conv2d(x, weight, bias, 1, dilation, dilation)`` for those layers, with its gradients
(the operators ``romni::smallconv3x3`` and ``romni::smallconv3x3_weight_grad`` of
:mod:`romnistereo.accel.native`: the input gradient is the same kernel on the flipped, transposed weights; the
weight and bias gradients a float64 reduction over threads). :func:`supports` says where it applies: 4 -> 4,
3x3, stride 1, padding = dilation, one group, float32 CPU input stored channels-last, no autocast to a lower
precision, and the kernels built with AVX2 + FMA (:func:`romnistereo.accel.native.smallconv_available`).
Results equal oneDNN's up to rounding.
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
            and x.is_contiguous(memory_format=torch.channels_last) and native.smallconv_available())


def conv3x3(x: Tensor, weight: Tensor, bias: Tensor | None, dilation: int) -> Tensor:
    """``F.conv2d(x, weight, bias, 1, dilation, dilation)`` for x [N, 4, H, W] channels-last and weight
    [4, 4, 3, 3] (where :func:`supports` holds); channels-last [N, 4, H, W] out, differentiable in all three (the
    operator ``romni::smallconv3x3``)."""
    return native.smallconv3x3(x, weight, bias, dilation)
