"""Unary feature extractor of OmniMVS, shared by the four fisheye cameras (paper Sec. III-A).

The layer layout (names, order, shapes) is that of the official ``FeatureLayers`` so that the
published RomniStereo weights load into it unchanged (``encoder.layers.<i>.conv|bn.*``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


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
        """x: [B, Cin, H, W] -> [B, Cout, H', W']; ``residual`` (if given) has the output's shape."""
        x = self.conv(x)
        if self.bn is not None:
            x = self.bn(x)
        if residual is not None:
            x = x + residual
        return F.relu(x) if self.use_relu else x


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
        centred_init: initialise the final conv's kernel to zero mean per output channel. The residual stream
            it reads is non-negative (ReLU outputs and their sums), so a default kernel turns its mean into an
            offset common to every feature, and every correlation starts as mostly that offset's square; a
            centred kernel maps a constant input to the bias alone. Not the official init (PyTorch's default).
    """

    def __init__(self, base_channel: int = 4, use_rgb: bool = False, downsample_twice: bool = False,
                 centred_init: bool = False) -> None:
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
        if centred_init:
            kernel = self.layers[-1].conv.weight
            with torch.no_grad():
                kernel.sub_(kernel.mean(dim=(1, 2, 3), keepdim=True))

    def forward(self, images: Tensor) -> Tensor:
        """images: [N, Cin, H, W] (N = batch x cameras; any intensity scale the data pipeline chose).

        Returns fisheye feature maps [N, C, Hf, Wf] with Hf = ceil(H/2) (ceil(H/4) with downsample_twice).
        """
        if not self.use_rgb:
            # Grey input: sum over the input channels, exactly as the official extractor.
            images = images.sum(dim=1, keepdim=True)
        x = self.layers[0](images)
        # Eight residual pairs: x <- layer_{i+1}(layer_i(x)) + x.
        for i in range(1, len(self.layers) - 1, 2):
            x = self.layers[i + 1](self.layers[i](x), residual=x)
        return self.layers[-1](x)
