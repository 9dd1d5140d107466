"""The adaptive context on a channels-last context volume (the fused cost volume's layout): each read is two row
gathers of C contiguous values per pixel instead of 2C strided ones, and in training every read's gradient goes
into one buffer (:class:`~romnistereo.accel.gradbank.GradientBank`) instead of a zero volume per read.

:class:`FastAdaptiveContext` is a drop-in for :class:`romnistereo.model.context.AdaptiveContext` (same values, same
gradients); on a volume of another layout it reads as the reference does.
"""

from __future__ import annotations

import weakref

import torch
from torch import Tensor

from romnistereo.accel.gradbank import GradientBank
from romnistereo.model.context import AdaptiveContext, depth_taps


def _storage(volume: Tensor) -> Tensor | None:
    """The [B, h, w, n, C] storage of a channels-last [B, C, h, w, n] volume, None for another layout."""
    storage = volume.permute(0, 2, 3, 4, 1)
    return storage if storage.is_contiguous() else None


def _read_planes(storage: Tensor, first: Tensor, w0: Tensor, w1: Tensor) -> Tensor:
    rows = storage.reshape(-1, storage.shape[-1])
    planes = torch.index_select(rows, 0, torch.cat((first, first + 1)))
    return w0 * planes[: first.numel()] + w1 * planes[first.numel() :]


def _read_planes_backward(buffer: Tensor, grad: Tensor, first: Tensor, w0: Tensor, w1: Tensor) -> None:
    rows = buffer.view(-1, buffer.shape[-1])
    rows.index_add_(0, first, grad * w0)
    rows.index_add_(0, first + 1, grad * w1)


def _first_plane(storage: Tensor) -> Tensor:
    """Plane 0 of a channels-last volume's storage [B, h, w, n, C] -> [B, C, h, w] (contiguous)."""
    return storage[..., 0, :].permute(0, 3, 1, 2).contiguous()


def _first_plane_backward(buffer: Tensor, grad: Tensor) -> None:
    buffer[..., 0, :].add_(grad.permute(0, 2, 3, 1))


def _drop_slot(owner: weakref.ref, slot: tuple) -> None:
    module = owner()
    if module is not None and module.__dict__.get("_bank_slot") is slot:
        del module.__dict__["_bank_slot"]


class FastAdaptiveContext(AdaptiveContext):
    """:class:`AdaptiveContext` for channels-last context volumes. ``initial`` opens the gradient buffer of the
    volume it is given; the ``lookup`` calls of the same volume share it."""

    def _bank(self, context_volume: Tensor, storage: Tensor, create: bool) -> GradientBank | None:
        """The gradient buffer of ``context_volume`` (training only), opened by ``initial`` and shared by the lookups
        of the same volume. It is dropped when the volume is: never kept into the next forward pass."""
        slot = self.__dict__.get("_bank_slot")
        if slot is not None and slot[0]() is context_volume:
            return slot[1]
        if not create or not (torch.is_grad_enabled() and context_volume.requires_grad):
            return None
        slot = (weakref.ref(context_volume), GradientBank(storage))
        self.__dict__["_bank_slot"] = slot
        weakref.finalize(context_volume, _drop_slot, weakref.ref(self), slot)
        return slot[1]

    def initial(self, context_volume: Tensor) -> tuple[Tensor, Tensor]:
        storage = _storage(context_volume)
        if storage is None:
            return super().initial(context_volume)
        bank = self._bank(context_volume, storage, create=True)
        context = _first_plane(storage) if bank is None else bank.read(_first_plane, _first_plane_backward)
        return torch.tanh(self.state_conv(context)), torch.relu(context)

    def lookup(self, context_volume: Tensor, index: Tensor) -> Tensor:
        storage = _storage(context_volume)
        b, c, h, w, n = context_volume.shape
        if storage is None or n == 1:
            return super().lookup(context_volume, index)
        i0, w0, w1 = depth_taps(index, n)
        first = ((torch.arange(b * h * w, device=index.device) * n).view(b, 1, h, w) + i0).view(-1)
        w0 = w0.permute(0, 2, 3, 1).reshape(-1, 1).to(context_volume.dtype)  # [B*h*w, 1]
        w1 = w1.permute(0, 2, 3, 1).reshape(-1, 1).to(context_volume.dtype)
        if self.zero_beyond_last_plane:
            keep = (index.permute(0, 2, 3, 1) < n - 1).reshape(-1, 1).to(context_volume.dtype)
            w0, w1 = w0 * keep, w1 * keep
        bank = self._bank(context_volume, storage, create=False)
        if bank is not None:
            out = bank.read(_read_planes, _read_planes_backward, first, w0, w1)
        else:
            out = _read_planes(storage, first, w0, w1)
        return torch.relu(out.view(b, h, w, c).permute(0, 3, 1, 2).contiguous())

