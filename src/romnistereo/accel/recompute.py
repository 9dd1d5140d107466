"""Training-time memory: the ``model.recompute`` levels, applied to a built network from outside it.

Autograd keeps every tensor a backward formula needs until the backward pass reaches it. Some of those tensors
cost far more memory than time: the extractor's feature maps of the four cameras, a concatenation of tensors that
are kept anyway (the GRU's input [h, x]), or the ReLU output of a conv with few input channels (the motion encoder's
first layers; the residual and mask heads read the 2C = 8 hidden channels and keep 128). :func:`recompute` makes a
network's training steps recompute them in the backward pass instead (same gradients, same BatchNorm statistics):

- 'none' keeps every activation;
- 'light' (the config default) recomputes the whole extractor (``torch.utils.checkpoint``; its BatchNorm statistics
  are still updated once a step), the GRU's input concatenation and the motion encoder's first layers (36 -> 64
  1x1, 1 -> 64 7x7);
- 'cheap' also the hidden layers of the residual and mask heads (2C -> 128 3x3);
- 'all' each recurrent iteration's update block, the cost volume and the extractor.

Peak memory and step time of each level: BENCHMARKS.md ("training memory"). A level sets an instance ``forward``
on the components it recomputes, which calls the class's forward at call time, so the accelerations (class swaps,
:func:`romnistereo.accel.accelerate`) apply underneath, before or after. The GRU's concatenation is recognised
within its call (a torch function mode: the ``torch.cat`` whose first part is the hidden state), so the reference
and the fused GRU need nothing of it. The motion encoder and the heads are recomputed only where they are exactly
the reference classes (their recomputing forward restates theirs); a subclass keeps its activations.

Within a :class:`CheapRecompute` scope, :meth:`CheapRecompute.cheap` runs a function and arranges that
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
import logging
import weakref
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
import torch.utils.checkpoint
from torch import Tensor, nn
from torch.overrides import TorchFunctionMode

from romnistereo.model.romnistereo import BATCH_NORMS
from romnistereo.model.update import DepthHead, MotionEncoder

log = logging.getLogger(__name__)

#: The ``model.recompute`` levels, keeping the most first.
RECOMPUTE_LEVELS = ("none", "light", "cheap", "all")
#: The level of a config without ``model.recompute`` (and of the benchmark's default training case).
DEFAULT_LEVEL = "light"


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


# -- the levels ------------------------------------------------------------------------------------------------

Run = Callable[..., Any]


class _Recomputing:
    """A component's instance ``forward``: in a training step (grad mode, the component in training mode),
    ``run(component, forward, *args, **kwargs)`` with the class's forward (the reference's or an acceleration's,
    whichever is applied when it is called); the class's forward otherwise."""

    def __init__(self, module: nn.Module, level: str, run: Run) -> None:
        self.module, self.level, self.run = module, level, run

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        module = self.module
        forward = type(module).forward.__get__(module)
        if torch.is_grad_enabled() and module.training:
            return self.run(module, forward, *args, **kwargs)
        return forward(*args, **kwargs)


def _checkpointed(module: nn.Module, forward: Run, *args: Any, **kwargs: Any) -> Any:
    """``forward`` recomputed in the backward pass; the recomputation restores the BatchNorm running statistics
    afterwards, so that a step updates them once, as without it."""
    calls = [0]

    def run(*inputs: Any) -> Any:
        calls[0] += 1
        # (statistic, its value before the recomputation) for every BatchNorm buffer; none on the first call.
        saved = [(t, t.clone()) for m in module.modules() if calls[0] > 1 and isinstance(m, BATCH_NORMS)
                 for t in (m.running_mean, m.running_var, m.num_batches_tracked) if t is not None]
        try:
            return forward(*inputs, **kwargs)
        finally:
            for t, before in saved:
                t.copy_(before)

    return torch.utils.checkpoint.checkpoint(run, *args, use_reentrant=False)


def _cat_channels(*parts: Tensor) -> Tensor:
    return torch.cat(parts, dim=1)


class _HiddenConcatenation(TorchFunctionMode):
    """Within a GRU's call: its concatenation [h, x] (the hidden state h first, along channels) becomes a
    :meth:`CheapRecompute.cheap` output, recomputed from its parts (h and the inputs, kept anyway)."""

    def __init__(self, rc: CheapRecompute, hidden: Tensor) -> None:
        super().__init__()
        self.rc, self.hidden = rc, hidden

    def __torch_function__(self, func: Callable, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
        kwargs = kwargs or {}
        if func is torch.cat:
            parts = args[0] if args else kwargs.get("tensors")
            dim = args[1] if len(args) > 1 else kwargs.get("dim", 0)
            if isinstance(parts, (list, tuple)) and parts and parts[0] is self.hidden and dim == 1:
                return self.rc.cheap(_cat_channels, *parts)
        return func(*args, **kwargs)


def _gru(gru: nn.Module, forward: Run, h: Tensor, *x_list: Tensor) -> Tensor:
    with CheapRecompute() as rc, _HiddenConcatenation(rc, h):
        return forward(h, *x_list)


def _motion_encoder(enc: MotionEncoder, forward: Run, corr: Tensor, index: Tensor) -> tuple[Tensor, Tensor]:
    """:meth:`MotionEncoder.forward` with its first layers recomputed."""

    def corr_layer(c: Tensor) -> Tensor:
        return F.relu(enc.convc1(c), inplace=True)

    def index_layer(i: Tensor) -> Tensor:
        return F.relu(enc.convd1(i), inplace=True)

    with CheapRecompute() as rc:
        cor = enc.convc2(rc.cheap(corr_layer, corr))
        dep = enc.convd2(rc.cheap(index_layer, index))
        both = F.relu(torch.cat([cor, dep], dim=1), inplace=True)
        del cor, dep
        return F.relu(enc.conv(both), inplace=True), index


def _depth_head(head: DepthHead, forward: Run, x: Tensor) -> Tensor:
    """:meth:`DepthHead.forward` with its 128-channel hidden layer recomputed."""

    def hidden(t: Tensor) -> Tensor:
        return head.relu(head.conv1(t))

    with CheapRecompute() as rc:
        return head.conv2(rc.cheap(hidden, x))


def _mask_head(mask: nn.Sequential, forward: Run, x: Tensor) -> Tensor:
    """The mask head (conv, ReLU, conv) with its 128-channel hidden layer recomputed."""

    def hidden(t: Tensor) -> Tensor:
        return mask[1](mask[0](t))

    with CheapRecompute() as rc:
        return mask[2](rc.cheap(hidden, x))


@dataclass(frozen=True)
class _Part:
    """A component a level recomputes: its path in the network, how, and the exact class it must have (None: any)."""

    path: str
    run: Run
    exact: Callable[[nn.Module], bool] | None = None


def _is_mask_head(m: nn.Module) -> bool:
    return type(m) is nn.Sequential and len(m) == 3 and type(m[1]) is nn.ReLU


_LIGHT = (_Part("encoder", _checkpointed), _Part("update_block.gru", _gru),
          _Part("update_block.encoder", _motion_encoder, lambda m: type(m) is MotionEncoder))
_PARTS: dict[str, tuple[_Part, ...]] = {
    "none": (),
    "light": _LIGHT,
    "cheap": (*_LIGHT, _Part("update_block.depth_head", _depth_head, lambda m: type(m) is DepthHead),
              _Part("update_block.mask", _mask_head, _is_mask_head)),
    "all": (_Part("encoder", _checkpointed), _Part("cost_volume", _checkpointed),
            _Part("update_block", _checkpointed)),
}


def check_level(level: object) -> str:
    """``level`` if it is one of :data:`RECOMPUTE_LEVELS`, else a ValueError naming the config key."""
    if level not in RECOMPUTE_LEVELS:
        raise ValueError(f"model.recompute must be one of {', '.join(RECOMPUTE_LEVELS)}, got {level!r}")
    return str(level)


def recompute(model: nn.Module, level: str) -> nn.Module:
    """Make the training steps of ``model`` (a :class:`~romnistereo.model.RomniStereo`, or any network with its
    ``encoder``, ``cost_volume`` and ``update_block``) recompute ``level``'s activations in the backward pass
    instead of keeping them (see the module's docstring); undoes the level set before. Returns ``model``.

    Raises:
        ValueError: ``level`` is not one of :data:`RECOMPUTE_LEVELS`.
    """
    level = check_level(level)
    for m in model.modules():
        if isinstance(m.__dict__.get("forward"), _Recomputing):
            del m.__dict__["forward"]
    for part in _PARTS[level]:
        try:
            module = model.get_submodule(part.path)
        except AttributeError:
            log.info("model.recompute=%s: the network has no %s; it keeps its activations", level, part.path)
            continue
        if part.exact is not None and not part.exact(module):
            log.info("model.recompute=%s: %s is a %s, not the reference component; it keeps its activations", level,
                     part.path, type(module).__qualname__)
            continue
        module.__dict__["forward"] = _Recomputing(module, level, part.run)
    return model


def recompute_level(model: nn.Module) -> str:
    """The level :func:`recompute` set on ``model`` ('none' where it set none)."""
    for m in model.modules():
        forward = m.__dict__.get("forward")
        if isinstance(forward, _Recomputing):
            return forward.level
    return "none"
