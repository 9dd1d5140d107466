"""The extractor on CPU: BatchNorm folded into the conv in eval mode, channels-last layouts, the 4-channel C convs,
Winograd 3x3 convs, and inference one image at a time (its feature maps then stay in the caches).

Drop-ins for :class:`romnistereo.model.extractor.ConvBNReLU` and :class:`~romnistereo.model.extractor.UnaryExtractor`
(same parameters, outputs equal up to rounding, same gradients); measurements in BENCHMARKS.md.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from romnistereo.accel import clbatchnorm, fastconv, smallconv
from romnistereo.model.extractor import ConvBNReLU, UnaryExtractor


class FastConvBNReLU(ConvBNReLU):
    """:class:`ConvBNReLU` on CPU float32."""

    def forward(self, x: Tensor, residual: Tensor | None = None) -> Tensor:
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
        # BatchNorm in eval mode (inference, or frozen BN) folds into the conv's weight and bias: one pass fewer over
        # the feature map, gradients still reach every parameter; the residual and ReLU then run in place.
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
            return smallconv.conv3x3(x, weight, bias, c.dilation[0])
        # Winograd (NNPACK) takes NCHW only; a channels-last input stays on oneDNN rather than pay a conversion.
        if self.winograd_eligible and x.is_contiguous():
            return fastconv.conv2d(x, weight, bias, c.padding)
        if c.in_channels == 1 and c.dilation == (1, 1) and c.groups == 1 and c.stride[0] == c.stride[1]:
            # The first layer of grey input: its weight gradient as an im2col product.
            return fastconv.conv2d(x, weight, bias, c.padding, c.stride[0])
        return F.conv2d(x, weight, bias, c.stride, c.padding, c.dilation, c.groups)


class FastUnaryExtractor(UnaryExtractor):
    """:class:`UnaryExtractor` on CPU float32: channels-last below the Winograd channel count (oneDNN's channels-last
    kernels and the C kernels are faster there), one image at a time in inference. Its layers are expected to be
    :class:`FastConvBNReLU` (the registry applies both)."""

    def forward(self, images: Tensor) -> Tensor:
        if not self.use_rgb:
            images = images.sum(dim=1, keepdim=True)
        if not (torch.is_grad_enabled() and (images.requires_grad or any(p.requires_grad for p in self.parameters()))):
            return self._forward_inference(images)
        x = self.layers[0](images)
        if not fastconv.would_use_winograd(x, self.layers[1].conv.weight):
            x = x.contiguous(memory_format=torch.channels_last)
        for i in range(1, len(self.layers) - 1, 2):
            x = self.layers[i + 1](self.layers[i](x), residual=x)
        return self.layers[-1](x)

    def _forward_inference(self, images: Tensor) -> Tensor:
        """One image at a time. Where the 3x3 convs take the Winograd path (many channels), NCHW for them and
        channels-last for the dilated ones; otherwise channels-last throughout. Returns channels-last
        [N, C, Hf, Wf], the layout the fused sweep wants."""
        out = images.new_empty(0)
        for n in range(images.shape[0]):
            x = self.layers[0](images[n : n + 1])
            winograd = fastconv.would_use_winograd(x, self.layers[1].conv.weight)
            if not winograd:
                x = x.contiguous(memory_format=torch.channels_last)
            for i in range(1, len(self.layers) - 1, 2):
                if winograd and not getattr(self.layers[i], "winograd_eligible", False):
                    x = x.contiguous(memory_format=torch.channels_last)
                x = self.layers[i + 1](self.layers[i](x), residual=x)
            x = self.layers[-1](x)
            if n == 0:
                out = torch.empty((images.shape[0], *x.shape[1:]), dtype=x.dtype, device=x.device,
                                  memory_format=torch.channels_last)
            out[n : n + 1] = x
        return out
