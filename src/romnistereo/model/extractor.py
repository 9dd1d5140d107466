"""Unary feature extractor of OmniMVS, shared by the four fisheye cameras (paper Sec. III-A).

The layer layout (names, order, shapes) is that of the official ``FeatureLayers`` so that the
published RomniStereo weights load into it unchanged (``encoder.layers.<i>.conv|bn.*``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


#: From this many channels the CPU extractor runs channels-last.
CHANNELS_LAST_MIN_CHANNELS = 16


class ConvBNReLU(nn.Module):
    """A 2-D convolution, optional BatchNorm, optional residual addition, optional ReLU.

    Attribute names ``conv`` and ``bn`` follow the official ``Conv2D`` block, so state_dict keys match.
    The residual is added after BN and before ReLU, as in the official block.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        stride: int = 1,
        padding: int = 1,
        dilation: int = 1,
        bn: bool = True,
        relu: bool = True,
    ) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size, stride, padding=padding, dilation=dilation)
        self.bn = nn.BatchNorm2d(out_channels) if bn else None
        self.use_relu = relu

    def forward(self, x: Tensor, residual: Tensor | None = None) -> Tensor:
        """x: [B, Cin, H, W] -> [B, Cout, H', W']; ``residual`` (if given) has the output's shape.

        With the BatchNorm in eval mode (inference, or frozen BN) it is folded into the conv's weight and bias,
        which saves a pass over the feature map (same values up to rounding; gradients still reach every
        parameter). The residual addition and the ReLU then run in place on the conv's fresh output.
        """
        conv, bn = self.conv, self.bn
        if bn is not None and bn.training:
            x = bn(conv(x))
            if residual is not None:
                x = x + residual
            return F.relu(x) if self.use_relu else x
        weight, bias = conv.weight, conv.bias
        if bn is not None:
            scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
            weight = weight * scale[:, None, None, None]
            bias = (bias - bn.running_mean) * scale + bn.bias
        x = F.conv2d(x, weight, bias, conv.stride, conv.padding, conv.dilation, conv.groups)
        if residual is not None:
            x = x.add_(residual)
        return x.relu_() if self.use_relu else x


class UnaryExtractor(nn.Module):
    """OmniMVS unary feature CNN (18 layers).

    Layout: one 5x5 stride-2 conv (or, with ``downsample_twice``, that conv followed by a dilated 3x3
    stride-2 conv), five residual pairs of 3x3 convs, three residual pairs of dilated (2, 3, 4) 3x3
    convs, then a final 3x3 conv without BN and ReLU.

    Args:
        base_channel: C, the number of feature channels of every layer.
        use_rgb: if True the input has 3 channels; otherwise the input channels are summed into one grey
            channel first (as the official extractor does, which is a no-op for 1-channel input).
        downsample_twice: output at 1/4 instead of 1/2 of the input resolution.
    """

    def __init__(self, base_channel: int = 4, use_rgb: bool = False, downsample_twice: bool = False) -> None:
        super().__init__()
        c = base_channel
        self.use_rgb = use_rgb
        self.downsample_twice = downsample_twice
        in_channels = 3 if use_rgb else 1
        first: nn.Module
        if downsample_twice:
            first = nn.Sequential(
                ConvBNReLU(in_channels, c, 5, 2, 2),
                ConvBNReLU(c, c, 3, 2, 2, dilation=2),
            )
        else:
            first = ConvBNReLU(in_channels, c, 5, 2, 2)
        layers: list[nn.Module] = [first]
        layers += [ConvBNReLU(c, c, 3, 1, 1) for _ in range(10)]
        for d in (2, 3, 4):
            layers += [ConvBNReLU(c, c, 3, 1, d, dilation=d) for _ in range(2)]
        layers.append(ConvBNReLU(c, c, 3, 1, 1, bn=False, relu=False))
        self.layers = nn.ModuleList(layers)

    def forward(self, images: Tensor) -> Tensor:
        """images: [N, Cin, H, W] (N = batch x cameras; any intensity scale the data pipeline chose).

        Returns fisheye feature maps [N, C, Hf, Wf] with Hf = ceil(H/2) (ceil(H/4) with downsample_twice).
        """
        if not self.use_rgb:
            # Grey input: sum over the input channels, exactly as the official extractor.
            images = images.sum(dim=1, keepdim=True)
        x = self.layers[0](images)
        if x.device.type == "cpu" and x.shape[1] >= CHANNELS_LAST_MIN_CHANNELS and not (
            torch.is_grad_enabled() and (x.requires_grad or any(p.requires_grad for p in self.parameters()))
        ):
            # Inference: oneDNN's channels-last 3x3 kernels are ~25 % faster from 16 channels on; the output is also
            # the layout the sweep's gather tables want. Not in training: their weight gradients are 2x slower
            # than NCHW's (BENCHMARKS.md).
            x = x.contiguous(memory_format=torch.channels_last)
        for i in range(1, 17, 2):
            x = self.layers[i + 1](self.layers[i](x), residual=x)
        return self.layers[17](x)
