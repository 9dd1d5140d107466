"""Unary feature extractor of OmniMVS, shared by the four fisheye cameras (paper Sec. III-A).

The layer layout (names, order, shapes) is that of the official ``FeatureLayers`` so that the
published RomniStereo weights load into it unchanged (``encoder.layers.<i>.conv|bn.*``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from romnistereo.accel import clbatchnorm, fastconv, smallconv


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
            x = self._conv(x, conv.weight, conv.bias)
            tiled = clbatchnorm.supports(x, bn)
            if tiled and residual is None and self.use_relu:
                return clbatchnorm.batch_norm(x, bn, relu=True)
            x = clbatchnorm.batch_norm(x, bn) if tiled else bn(x)
            if residual is not None:
                x = x + residual
            return F.relu(x) if self.use_relu else x
        weight, bias = conv.weight, conv.bias
        if bn is not None:
            scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
            weight = weight * scale[:, None, None, None]
            bias = (bias - bn.running_mean) * scale + bn.bias
        x = self._conv(x, weight, bias)
        if residual is not None:
            x = x.add_(residual)
        return x.relu_() if self.use_relu else x

    @property
    def winograd_eligible(self) -> bool:
        """A 3x3, stride-1, undilated conv: :func:`fastconv.conv2d` may run it as a Winograd conv."""
        c = self.conv
        return c.kernel_size == (3, 3) and c.stride == (1, 1) and c.dilation == (1, 1) and c.groups == 1

    def _conv(self, x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
        c = self.conv
        if smallconv.supports(x, c):
            # 4 -> 4 channels (C = 4), channels-last: the C kernels, 2-4x faster than oneDNN's there.
            return smallconv.conv3x3(x, weight, bias, c.dilation[0])
        # Winograd (NNPACK) takes NCHW only; a channels-last input stays on oneDNN rather than pay a conversion.
        if self.winograd_eligible and x.is_contiguous():
            return fastconv.conv2d(x, weight, bias, c.padding)
        if c.in_channels == 1 and c.dilation == (1, 1) and c.groups == 1 and c.stride[0] == c.stride[1]:
            # The first layer of grey input: its weight gradient as an im2col product (fastconv).
            return fastconv.conv2d(x, weight, bias, c.padding, c.stride[0])
        return F.conv2d(x, weight, bias, c.stride, c.padding, c.dilation, c.groups)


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
        if images.device.type == "cpu" and not (
            torch.is_grad_enabled() and (images.requires_grad or any(p.requires_grad for p in self.parameters()))
        ):
            return self._forward_cpu_inference(images)
        x = self.layers[0](images)
        if x.device.type == "cpu" and not fastconv.would_use_winograd(x, self.layers[1].conv.weight):
            # Few channels (no Winograd): channels-last, whose oneDNN backward is ~1.5x faster there (4 -> 4 3x3
            # at 4 x 384x400, in a training step: 24 vs 39 ms), and which the C = 4 kernels (smallconv) and
            # clbatchnorm's BatchNorm take.
            x = x.contiguous(memory_format=torch.channels_last)
        for i in range(1, 17, 2):
            x = self.layers[i + 1](self.layers[i](x), residual=x)
        return self.layers[17](x)

    def _forward_cpu_inference(self, images: Tensor) -> Tensor:
        """CPU inference, one image at a time (its feature maps then stay in the caches: 10-20 % faster from
        C = 8 on). Layout: where the 3x3 convs take the Winograd path (C >= 32), NCHW for them and channels-last
        for the dilated ones; otherwise channels-last throughout (oneDNN's channels-last 3x3 kernels are 12-35 %
        faster from 4 channels on). Returns channels-last [N, C, Hf, Wf], the layout the sweep tables want.
        (Training runs all cameras as one batch, channels-last too below the Winograd channel count.)"""
        out = images.new_empty(0)
        for n in range(images.shape[0]):
            x = self.layers[0](images[n : n + 1])
            winograd = fastconv.would_use_winograd(x, self.layers[1].conv.weight)
            if not winograd:
                x = x.contiguous(memory_format=torch.channels_last)
            for i in range(1, 17, 2):
                if winograd and not self.layers[i].winograd_eligible:
                    x = x.contiguous(memory_format=torch.channels_last)
                x = self.layers[i + 1](self.layers[i](x), residual=x)
            x = self.layers[17](x)
            if n == 0:
                out = torch.empty((images.shape[0], *x.shape[1:]), dtype=x.dtype, device=x.device,
                                  memory_format=torch.channels_last)
            out[n : n + 1] = x
        return out
