"""One gradient buffer for many sparse reads of the same tensor (training-time memory traffic).

The recurrent loop reads the context volume (one plane pair per pixel) and the correlation pyramid (a few
taps per pixel) 11-12 times. Through plain autograd each read's backward materialises a full-size zero tensor,
scatters its few values into it, and the engine then adds the 12 full-size gradients: ~24 full passes over
the volume (at C = 32, 300 MB each) for gradients that touch a small fraction of it.

A :class:`GradientBank` instead scatters every read's contribution into one buffer, allocated once:

    bank = GradientBank(volume)          # volume: the tensor read many times
    out = bank.read(fn, bwd, *args)      # fn(volume_data, *args) -> out; bwd(buffer, grad_out, *args) adds
                                         # the read's gradient into buffer in place

Autograd ordering: the bank's opening node outputs a scalar token that every read takes as an input, so the
opening node's backward (which hands the buffer to ``volume``'s producer) runs after all reads' backwards.
Reads outside grad mode, or when ``volume`` does not require grad, are plain calls. (The bank holds the token;
the autograd nodes hold only the bank's buffer holder, never the bank, so there is no reference cycle through
autograd's C++ objects.)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor


class _Store:
    """The shared gradient buffer (what the autograd nodes hold)."""

    def __init__(self, tensor: Tensor) -> None:
        self.data = tensor.detach()
        self.buffer: Tensor | None = None


class _Open(torch.autograd.Function):
    @staticmethod
    def forward(ctx, tensor: Tensor, store: _Store) -> Tensor:  # noqa: ANN001
        ctx.store = store
        return tensor.new_zeros(())

    @staticmethod
    def backward(ctx, _token_grad: Tensor):  # noqa: ANN001, ANN205
        store: _Store = ctx.store
        grad, store.buffer = store.buffer, None
        if grad is None:
            grad = torch.zeros_like(store.data)
        return grad, None


class _Read(torch.autograd.Function):
    @staticmethod
    def forward(ctx, token: Tensor, store: _Store, fn: Callable, bwd: Callable, *args: Any) -> Tensor:  # noqa: ANN001
        ctx.store, ctx.bwd, ctx.args = store, bwd, args
        return fn(store.data, *args)

    @staticmethod
    def backward(ctx, grad: Tensor):  # noqa: ANN001, ANN205
        store: _Store = ctx.store
        if store.buffer is None:
            store.buffer = torch.zeros_like(store.data)
        with torch.no_grad():
            ctx.bwd(store.buffer, grad, *ctx.args)
        return (torch.zeros((), dtype=grad.dtype, device=grad.device), None, None, None) + (None,) * len(ctx.args)


class GradientBank:
    """See the module docstring. ``tensor`` is the tensor read many times (its autograd history is kept)."""

    def __init__(self, tensor: Tensor) -> None:
        self.tensor = tensor
        self.active = torch.is_grad_enabled() and tensor.requires_grad
        self._store = _Store(tensor) if self.active else None
        self._token = _Open.apply(tensor, self._store) if self.active else None

    def read(self, fn: Callable[..., Tensor], bwd: Callable[..., None], *args: Any) -> Tensor:
        """``fn(tensor, *args)``, with ``bwd(buffer, grad_out, *args)`` adding its gradient into the buffer."""
        if self.active and torch.is_grad_enabled():
            return _Read.apply(self._token, self._store, fn, bwd, *args)
        return fn(self.tensor, *args)
