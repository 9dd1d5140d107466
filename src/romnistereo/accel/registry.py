"""The one seam between the reference network and its accelerations.

An :class:`Acceleration` is a drop-in for one exact component type: its ``replacement`` subclasses the ``target``
and changes only how the forward pass is computed (same inputs, outputs, parameters, buffers and gradients), so it
is applied by switching the module's class, and undone by switching it back. It replaces only what it was written
for: a module whose type *is* the target (never a subclass: a researcher's variant), whose submodules it reads are
exactly of the types it declares (``children``), with no hooks it would bypass (the rule is
:func:`romnistereo.accel.exact.refusal`). A module that fails this stays on the reference path; :func:`accelerate`
logs it (INFO) and :func:`refused_accelerations` lists it.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from romnistereo.accel import exact
from romnistereo.accel.context import FastAdaptiveContext
from romnistereo.accel.extractor import FastConvBNReLU, FastUnaryExtractor
from romnistereo.accel.update import FastConvGRU, FastPanoConv2d
from romnistereo.accel.volumes import FusedCostVolume, generator_refusal
from romnistereo.model.context import AdaptiveContext
from romnistereo.model.cost_volume import CostVolume
from romnistereo.model.extractor import ConvBNReLU, UnaryExtractor
from romnistereo.model.update import ConvGRU, PanoConv2d

log = logging.getLogger(__name__)

BACKENDS = ("auto", "reference")


@dataclass(frozen=True)
class Acceleration:
    """A drop-in for one exact component type.

    Attributes:
        name: what the run folder records.
        target: the reference component class it replaces (exactly this class, never a subclass).
        replacement: a subclass of ``target`` that adds no parameters or buffers.
        supports: ``supports(device, dtype)``: whether it runs (and is faster) there.
        children: the exact types of the target's submodules that the replacement reads the weights of or computes
            the forward of itself (an applied acceleration's replacement of one counts as that type). Empty: it
            calls every submodule through its own forward. Otherwise every submodule must be one of them, with no
            hooks.
        refuses: ``refuses(module, model)``: a further reason to leave this module of this model on the reference
            path, or None; e.g. the fused cost volume's for the model's generator, which it computes itself.
    """

    name: str
    target: type[nn.Module]
    replacement: type[nn.Module]
    supports: Callable[[torch.device, torch.dtype], bool]
    children: tuple[type[nn.Module], ...] = ()
    refuses: Callable[[nn.Module, nn.Module], str | None] | None = None

    def __post_init__(self) -> None:
        if not issubclass(self.replacement, self.target):
            raise TypeError(f"acceleration {self.name}: {self.replacement.__name__} must subclass "
                            f"{self.target.__name__}")


def _cpu_float32(device: torch.device, dtype: torch.dtype) -> bool:
    return device.type == "cpu" and dtype == torch.float32


def _extractor(device: torch.device, dtype: torch.dtype) -> bool:
    # The layouts and the BatchNorm folding pay off on any CPU; the C convs are used where they are built.
    return _cpu_float32(device, dtype)


def _generator_refusal(module: nn.Module, model: nn.Module) -> str | None:
    # The generator is the model's (passed to the cost volume at call time); a bare cost volume gets the fused
    # pass, which checks the generator it is given at each call.
    generator = getattr(model, "volume_gen", None)
    return None if generator is None else generator_refusal(generator, "volume_gen")


_REGISTRY: tuple[Acceleration, ...] = (
    # Reads conv's and bn's parameters and statistics.
    Acceleration("extractor.conv_bn_relu", ConvBNReLU, FastConvBNReLU, _extractor, (nn.Conv2d, nn.BatchNorm2d)),
    # Calls its layers one image at a time, in its own layouts, and reads the layers' conv weights.
    Acceleration("extractor.layout", UnaryExtractor, FastUnaryExtractor, _extractor,
                 (nn.ModuleList, nn.Sequential, ConvBNReLU, nn.Conv2d, nn.BatchNorm2d)),
    Acceleration("cost_volume.fused", CostVolume, FusedCostVolume, _cpu_float32, refuses=_generator_refusal),
    Acceleration("context.channels_last", AdaptiveContext, FastAdaptiveContext, _cpu_float32),
    Acceleration("update.fast_conv", PanoConv2d, FastPanoConv2d, _cpu_float32),
    # Runs convz, convr (and convq's input part) as one conv of their stacked weights.
    Acceleration("update.fused_gru_gates", ConvGRU, FastConvGRU, _cpu_float32, (PanoConv2d,)),
)


def registered() -> list[Acceleration]:
    """Every acceleration the package has."""
    return list(_REGISTRY)


def _model_device_dtype(model: nn.Module, device: torch.device | str | None = None,
                        dtype: torch.dtype | None = None) -> tuple[torch.device, torch.dtype]:
    """``device`` and ``dtype`` where given, else those of the model's parameters (CPU float32 without any)."""
    default_device, default_dtype = torch.device("cpu"), torch.float32
    for p in model.parameters():
        default_device, default_dtype = p.device, p.dtype
        break
    return torch.device(device) if device is not None else default_device, dtype or default_dtype


def _refusal(acc: Acceleration, module: nn.Module, model: nn.Module) -> str | None:
    """Why ``acc`` must leave ``module`` (of exactly its target type) on the reference path, or None."""
    replacements = {a.target: a.replacement for a in _REGISTRY}
    children = [*acc.children, *(replacements[c] for c in acc.children if c in replacements)]
    reason = exact.refusal(module, children)
    if reason is None and acc.refuses is not None:
        reason = acc.refuses(module, model)
    return reason


def _plan(model: nn.Module, backend: str, device: torch.device,
          dtype: torch.dtype) -> tuple[list[tuple[nn.Module, Acceleration]], list[str]]:
    """The modules ``backend`` accelerates on ``device`` / ``dtype`` with which acceleration, and the refusals
    ('NAME at PATH: REASON'). Reads the model applied or not: a replacement counts as its target."""
    if backend not in BACKENDS:
        raise ValueError(f"model.backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "reference":
        return [], []
    originals = {acc.replacement: acc.target for acc in _REGISTRY}
    active = {acc.target: acc for acc in _REGISTRY if acc.supports(device, dtype)}
    chosen, refused = [], []
    for path, module in model.named_modules():
        acc = active.get(originals.get(type(module), type(module)))
        if acc is None:
            continue
        reason = _refusal(acc, module, model)
        if reason is None:
            chosen.append((module, acc))
        else:
            refused.append(f"{acc.name} at {path or type(model).__name__}: {reason}")
    return chosen, refused


def accelerate(model: nn.Module, backend: str = "auto", device: torch.device | str | None = None,
               dtype: torch.dtype | None = None) -> list[str]:
    """Apply the accelerations of ``backend`` to every submodule of ``model`` (itself included) whose type is exactly
    an acceleration's target and that passes its checks (see the module's docstring), after undoing any applied
    before; return the names applied (sorted, each once). Each module left on the reference path by a check is
    logged (INFO) with its path and the reason (also :func:`refused_accelerations`).

    Hooks are checked here: register them before, or call ``accelerate`` again after registering them.

    Args:
        model: a network built from :mod:`romnistereo.model` components (any module tree).
        backend: 'auto' (every acceleration that supports the device and dtype) or 'reference' (none).
        device, dtype: where the model runs (default: those of its parameters). Call again after moving the model
            to another device: the accelerations are chosen for one device.
    """
    device, dtype = _model_device_dtype(model, device, dtype)
    chosen, refused = _plan(model, backend, device, dtype)
    originals = {acc.replacement: acc.target for acc in _REGISTRY}
    for module in model.modules():
        original = originals.get(type(module))
        if original is not None:
            module.__class__ = original
    for module, acc in chosen:
        module.__class__ = acc.replacement
    for refusal in refused:
        log.info("acceleration %s; that module stays on the reference path", refusal)
    bf16_cpu = getattr(model, "precision", None) == "bf16" and device.type == "cpu"
    if backend != "reference" and bf16_cpu and not native_bf16_cpu():
        warnings.warn("precision='bf16' on a CPU without native bf16 units (AVX512-BF16/AMX): oneDNN emulates it and "
                      "it is much slower than fp32 here", RuntimeWarning, stacklevel=2)
    return sorted({acc.name for _, acc in chosen})


def refused_accelerations(model: nn.Module, backend: str = "auto", device: torch.device | str | None = None,
                          dtype: torch.dtype | None = None) -> list[str]:
    """The modules of ``model`` that :func:`accelerate` with these arguments leaves on the reference path although
    an acceleration targets their type, each as 'NAME at PATH: REASON' (a subclassed submodule, a hook); [] for
    'reference'."""
    return _plan(model, backend, *_model_device_dtype(model, device, dtype))[1]


def applied_accelerations(model: nn.Module) -> list[str]:
    """The names of the accelerations currently applied to ``model`` (sorted)."""
    names = {acc.replacement: acc.name for acc in _REGISTRY}
    return sorted({names[type(m)] for m in model.modules() if type(m) in names})


def native_bf16_cpu() -> bool:
    """Whether this CPU has bf16 units oneDNN uses (a private torch query; False where this torch lacks it)."""
    query = getattr(getattr(torch.ops, "mkldnn", None), "_is_mkldnn_bf16_supported", None)
    try:
        return bool(query()) if query is not None else False
    except RuntimeError:
        return False


__all__ = ["BACKENDS", "Acceleration", "accelerate", "applied_accelerations", "native_bf16_cpu",
           "refused_accelerations", "registered"]
