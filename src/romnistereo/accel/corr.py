"""The correlation lookup in training and on CPU: the iterations' gradients into one buffer
(:class:`~romnistereo.accel.gradbank.GradientBank`), and the lookup as a C kernel where it is built.

:class:`FastCorrPyramid` is a drop-in for :class:`romnistereo.model.corr.CorrPyramid` (same values, same gradients);
the fused cost volume (:mod:`romnistereo.accel.volumes`) builds it.
"""

from __future__ import annotations

import torch
from torch import Tensor

from romnistereo.accel.gradbank import GradientBank
from romnistereo.accel.native import ops
from romnistereo.model.corr import CorrPyramid, _lookup, _taps


def _lookup_backward(buffer: Tensor, grad: Tensor, pos: Tensor, consts: tuple[Tensor, Tensor, Tensor, Tensor]) -> None:
    # The taps are recomputed from the estimate instead of kept for each iteration (int64 taps and their fractions).
    taps, frac = _taps(pos, consts)
    # Each tap's gradient from the two samples beside it, then one scatter (the lerp of overlapping slices would
    # zero-fill a full tap tensor per slice and add them).
    weight = frac.to(grad.dtype)[..., None]
    g = grad.new_empty(taps.shape)
    torch.mul(grad, 1 - weight, out=g[..., :-1])
    g[..., -1:].zero_()
    g[..., 1:].addcmul_(grad, weight)
    buffer.scatter_add_(-1, taps.flatten(-2), g.flatten(-2))


def _lookup_native(flat: Tensor, pos: Tensor, tables: tuple[Tensor, Tensor], radius: int) -> Tensor:
    return ops.corr_lookup(flat, pos, tables[0], tables[1], radius)


def _lookup_native_backward(buffer: Tensor, grad: Tensor, pos: Tensor, tables: tuple[Tensor, Tensor],
                            radius: int) -> None:
    ops.corr_lookup_backward_(buffer, grad, pos, tables[0], tables[1], radius)


class FastCorrPyramid(CorrPyramid):
    """:class:`CorrPyramid` whose lookups share one gradient buffer and run as a C kernel on contiguous float32 CPU
    pyramids (``native=True`` and the kernel built)."""

    native: bool = False

    def _build(self, corr: Tensor, num_levels: int, radius: int) -> None:
        super()._build(corr, num_levels, radius)
        self._bank = GradientBank(self.flat)
        self._tables = (torch.tensor(self._starts), torch.tensor(self.sizes))  # int64, for the C lookup

    @classmethod
    def from_correlation(cls, corr: Tensor, num_levels: int = 4, radius: int = 4,
                         native: bool = False) -> FastCorrPyramid:
        pyramid = cls.__new__(cls)
        pyramid.native = native and corr.device.type == "cpu" and corr.dtype == torch.float32
        pyramid._build(corr, num_levels, radius)
        return pyramid

    def __call__(self, index: Tensor) -> Tensor:
        b, _, h, w = index.shape
        pos = torch.nan_to_num(index[:, 0], nan=-1e4, posinf=1e4, neginf=-1e4)  # [B, h, w]
        if self.native and pos.dtype == torch.float32 and self.flat.is_contiguous():
            return self._bank.read(_lookup_native, _lookup_native_backward, pos, self._tables, self.radius)
        out = self._bank.read(_lookup, _lookup_backward, pos, self._consts)
        return out.view(b, h, w, -1).permute(0, 3, 1, 2).contiguous()
