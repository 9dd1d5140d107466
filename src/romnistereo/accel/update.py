"""The update block on CPU: Winograd and the other fast convs of :mod:`romnistereo.accel.fastconv`, and the GRU's
three gates as one conv. Drop-ins for :class:`romnistereo.model.update.PanoConv2d` and
:class:`~romnistereo.model.update.ConvGRU` (same parameters, outputs equal up to rounding, same gradients)."""

from __future__ import annotations

import torch
from torch import Tensor

from romnistereo.accel import fastconv
from romnistereo.model.update import ConvGRU, PanoConv2d

#: Largest hidden state (2C) for which the GRU runs its three gates as one conv: from 2C = 128 on the zero block
#: costs more than the saved pass (BENCHMARKS.md, "Tuning constants of the accelerations").
FUSED_GATES_MAX_HIDDEN = 64


def pano_conv(conv: PanoConv2d, x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    """``conv``'s padding and seam with a given weight / bias (several convs' weights stacked, so that convs sharing
    an input run as one), through :func:`fastconv.conv2d`."""
    x, padding = conv.pad_seam(x)
    return fastconv.conv2d(x, weight, bias, padding)


class FastPanoConv2d(PanoConv2d):
    """:class:`PanoConv2d` through :func:`fastconv.conv2d`."""

    def forward(self, x: Tensor) -> Tensor:
        return pano_conv(self, x, self.weight, self.bias)


class FastConvGRU(ConvGRU):
    """:class:`ConvGRU` with the gates as one conv. convq([r h, x]) = convq_h(r h) + convq_x(x), and convq_x reads
    the same input as convz and convr, so all three run as one conv over [h, x] (with a zero block for convq's h
    part), plus a small 2C -> 2C conv of r h; above :data:`FUSED_GATES_MAX_HIDDEN`, convz and convr as one conv."""

    def forward(self, h: Tensor, *x_list: Tensor) -> Tensor:
        hidden = h.shape[1]
        hx = torch.cat([h, *x_list], dim=1)
        wq = self.convq.weight
        if hidden <= FUSED_GATES_MAX_HIDDEN:
            wq_x = torch.cat([torch.zeros_like(wq[:, :hidden]), wq[:, hidden:]], dim=1)
            out = pano_conv(self.convz, hx, torch.cat([self.convz.weight, self.convr.weight, wq_x]),
                            torch.cat([self.convz.bias, self.convr.bias, self.convq.bias]))
            # split (not slices): its backward is one concatenation instead of zero-filled full-size gradients.
            zr, qx = torch.split(out, [2 * hidden, hidden], dim=1)
            z, r = torch.split(torch.sigmoid(zr), hidden, dim=1)
            q = torch.tanh(qx + pano_conv(self.convq, r * h, wq[:, :hidden], None))
        else:
            zr = torch.sigmoid(pano_conv(self.convz, hx, torch.cat([self.convz.weight, self.convr.weight]),
                                         torch.cat([self.convz.bias, self.convr.bias])))
            z, r = torch.split(zr, hidden, dim=1)
            q = torch.tanh(self.convq(torch.cat([r * h, *x_list], dim=1)))
        return torch.lerp(h, q.to(h.dtype), z.to(h.dtype))  # (1 - z) h + z q in one pass

