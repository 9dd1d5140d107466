"""Training-time memory: keep no copy of activations that are cheap to recompute.

Autograd keeps every tensor a backward formula needs until the backward pass reaches it. Some of those tensors
cost far more memory than time: a concatenation of tensors that are kept anyway (the GRU's input), or the ReLU
output of a conv with few input channels (the residual and mask heads read the 2C = 8 hidden channels and keep
128). Within a :class:`CheapRecompute` scope, :meth:`CheapRecompute.cheap` runs such a function and arranges that
every saving of its output, by the ops inside it and by later ops of the scope, keeps the function's (detached)
inputs and a way to recompute it instead; the backward pass recomputes it once, when it first needs it, and
keeps the recomputed tensor only while some backward node still refers to it.

    with CheapRecompute() as rc:                     # saved_tensors_hooks for the scope
        a = rc.cheap(lambda x: relu(conv1(x)), net)  # a is not kept; net is (conv1 keeps it anyway)
        out = conv2(a)                               # conv2's save of a is a recipe too

The recomputation runs the same function on the same inputs, without autograd, so it gives the same tensor as
the forward pass (the same kernels; any kernel choice that depends on grad mode must not change the values).
Outside grad mode, or when the scope is disabled, ``cheap`` is a plain call and no hooks are installed.

A marked tensor is recognised by its storage, geometry and autograd node (``grad_fn``). An in-place op in grad mode
gives the tensor a new node, so a changed tensor is kept as usual instead of being recomputed to its old value
(only public autograd API: no version counter). Use it only for functions without side effects (no BatchNorm
running statistics, no randomness) whose inputs are not modified in place afterwards, and change no marked tensor
in place under ``torch.no_grad()`` inside the scope: the recipe replaces autograd's own check for those.
"""

from __future__ import annotations

import contextlib
import weakref
from collections.abc import Callable, Iterator
from typing import Any

import torch
from torch import Tensor


class _Recipe:
    """How to rebuild one tensor: ``fn(*inputs)`` without autograd, under the autocast state of the forward pass;
    the result is shared by all its uses."""

    __slots__ = ("fn", "inputs", "_device", "_autocast", "_layout", "_value")

    def __init__(self, fn: Callable[..., Tensor], inputs: tuple[Any, ...], out: Tensor) -> None:
        self.fn = fn
        # Detached, so that the recipe (held by autograd nodes) holds no graph: no reference cycle through them.
        self.inputs = tuple(x.detach() if isinstance(x, Tensor) else x for x in inputs)
        device = out.device.type
        self._device = device
        self._autocast = (torch.is_autocast_enabled(device), torch.get_autocast_dtype(device))
        self._layout = (tuple(out.shape), out.stride(), out.dtype)
        self._value: Tensor | None = None

    def value(self) -> Tensor:
        if self._value is None:
            enabled, dtype = self._autocast
            with torch.no_grad(), torch.autocast(self._device, dtype=dtype, enabled=enabled):
                value = self.fn(*self.inputs)
            layout = (tuple(value.shape), value.stride(), value.dtype)
            if layout != self._layout:
                raise RuntimeError(f"recomputing a saved activation with {self.fn!r} gave shape, strides and dtype "
                                   f"{layout} instead of {self._layout}: the function must recompute exactly what "
                                   "it computed in the forward pass")
            self._value = value
        return self._value


class _Slot:
    """What autograd keeps for one saved tensor in the scope: the tensor, or the recipe that replaced it."""

    __slots__ = ("tensor", "recipe")

    def __init__(self, tensor: Tensor) -> None:
        self.tensor: Tensor | None = tensor
        self.recipe: _Recipe | None = None


#: A slot packed inside a :meth:`CheapRecompute.collect` block, with the autograd node of its tensor when it was
#: saved. The node is held by the block's list only: a slot (held by the node that saved it) holding its own
#: output's node would be a reference cycle.
_Collected = tuple[_Slot, Any]


def _key(t: Tensor) -> tuple:
    return (t.untyped_storage().data_ptr(), t.storage_offset(), tuple(t.shape), t.stride(), t.dtype, t.device)


class CheapRecompute:
    """A scope in which :meth:`cheap` outputs are recomputed in the backward pass instead of kept.

    Args:
        enabled: False makes the scope and :meth:`cheap` plain (no hooks, nothing recomputed).
    """

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        self._active = False
        self._hooks: Any = None
        self._collecting = 0
        self._slots: list[_Collected] = []  # slots packed while a collect() block runs (cheap() opens one)
        # key -> (weak reference to the tensor, its autograd node when marked, recipe); cleared when the scope ends
        self._marked: dict[tuple, tuple[weakref.ref, Any, _Recipe]] = {}

    def __enter__(self) -> CheapRecompute:
        self._active = self.enabled and torch.is_grad_enabled()
        if self._active:
            self._hooks = torch.autograd.graph.saved_tensors_hooks(self._pack, self._unpack)
            self._hooks.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._active:
            self._hooks.__exit__(*exc)
            self._hooks = None
        self._active = False
        self._slots.clear()
        self._marked.clear()

    @property
    def active(self) -> bool:
        """Whether the scope recomputes (enabled, entered in grad mode)."""
        return self._active

    def cheap(self, fn: Callable[..., Tensor], *inputs: Any) -> Tensor:
        """``fn(*inputs)``, whose output autograd will not keep in this scope (recomputed when needed)."""
        if not self._active:
            return fn(*inputs)
        with self.collect() as saved:
            out = fn(*inputs)
        return self.recompute_as(out, fn, *inputs, saved=saved)

    @contextlib.contextmanager
    def collect(self) -> Iterator[list[_Collected]]:
        """Record what autograd saves inside the block (pass the list as ``saved`` to :meth:`recompute_as`)."""
        first = len(self._slots)
        self._collecting += 1
        saved: list[_Collected] = []
        try:
            yield saved
        finally:
            self._collecting -= 1
            saved.extend(self._slots[first:])
            del self._slots[first:]

    def recompute_as(self, out: Tensor, fn: Callable[..., Tensor], *inputs: Any,
                     saved: list[_Collected] | None = None) -> Tensor:
        """Mark ``out`` so that its savings in this scope keep ``fn(*inputs)`` instead: the later ones, and those
        recorded in ``saved`` (by :meth:`collect` around the ops that made ``out``). The recomputation must give
        the same values and strides; it may differ from the forward computation (e.g. one that also updated
        running statistics, or whose inputs were only known after it ran). Returns ``out``."""
        if self._active:
            self._mark(out, fn, inputs, saved or [])
        return out

    def _mark(self, out: Tensor, fn: Callable[..., Tensor], inputs: tuple[Any, ...], slots: list[_Collected]) -> None:
        if not out.requires_grad:
            return
        recipe = _Recipe(fn, inputs, out)
        key, node = _key(out), out.grad_fn
        for slot, saved_node in slots:
            # Only saves of the final value (an in-place op's input, saved before the op gave it a new node, is left
            # alone).
            if slot.tensor is not None and saved_node is node and _key(slot.tensor) == key:
                slot.tensor, slot.recipe = None, recipe
        self._marked[key] = (weakref.ref(out), node, recipe)

    def _pack(self, t: Tensor) -> _Slot:
        slot = _Slot(t)
        entry = self._marked.get(_key(t))
        # The marked tensor must still be alive (else its memory may now hold another tensor) and unchanged (the same
        # autograd node: an in-place op would have replaced it).
        if entry is not None and entry[0]() is not None and t.grad_fn is entry[1]:
            slot.tensor, slot.recipe = None, entry[2]
        elif self._collecting:
            self._slots.append((slot, t.grad_fn))
        return slot

    @staticmethod
    def _unpack(slot: _Slot) -> Tensor:
        if slot.tensor is not None:
            return slot.tensor
        assert slot.recipe is not None
        return slot.recipe.value()


def cheap(rc: CheapRecompute | None, fn: Callable[..., Tensor], *inputs: Any) -> Tensor:
    """``rc.cheap(fn, *inputs)``, or the plain call without a scope."""
    return fn(*inputs) if rc is None else rc.cheap(fn, *inputs)
