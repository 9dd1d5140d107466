"""The one seam between the reference network and its accelerations.

An :class:`Acceleration` is a drop-in for one exact component type: its ``replacement`` subclasses the ``target``
and changes only how the forward pass is computed (same inputs, outputs, parameters, buffers and gradients), so it
is applied by switching the module's class, and undone by switching it back. A subclass of a target (a
researcher's variant) is never replaced: only modules whose type *is* the target are.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from romnistereo.accel.context import FastAdaptiveContext
from romnistereo.accel.extractor import FastConvBNReLU, FastUnaryExtractor
from romnistereo.accel.update import FastConvGRU, FastPanoConv2d
from romnistereo.accel.volumes import FUSED_FORMS, FusedCostVolume
from romnistereo.model.context import AdaptiveContext
from romnistereo.model.cost_volume import CostVolume
from romnistereo.model.extractor import ConvBNReLU, UnaryExtractor
from romnistereo.model.update import ConvGRU, PanoConv2d

BACKENDS = ("auto", "reference")


@dataclass(frozen=True)
class Acceleration:
    """A drop-in for one exact component type.

    Attributes:
        name: what the run folder records.
        target: the reference component class it replaces (exactly this class, never a subclass).
        replacement: a subclass of ``target`` that adds no parameters or buffers.
        supports: ``supports(device, dtype)``: whether it runs (and is faster) there.
        applies: ``applies(module, model)``: whether it changes anything for this module of this model (default:
            always); e.g. the fused cost volume only for the generators it has a fused form of.
    """

    name: str
    target: type[nn.Module]
    replacement: type[nn.Module]
    supports: Callable[[torch.device, torch.dtype], bool]
    applies: Callable[[nn.Module, nn.Module], bool] | None = None

    def __post_init__(self) -> None:
        if not issubclass(self.replacement, self.target):
            raise TypeError(f"acceleration {self.name}: {self.replacement.__name__} must subclass "
                            f"{self.target.__name__}")


def _cpu_float32(device: torch.device, dtype: torch.dtype) -> bool:
    return device.type == "cpu" and dtype == torch.float32


def _extractor(device: torch.device, dtype: torch.dtype) -> bool:
    # The layouts and the BatchNorm folding pay off on any CPU; the C convs are used where they are built.
    return _cpu_float32(device, dtype)


def _has_fused_form(module: nn.Module, model: nn.Module) -> bool:
    # The generator is the model's (passed to the cost volume at call time); a bare cost volume gets the fused
    # pass, which itself takes the reference path for a generator without a fused form.
    generator = getattr(model, "volume_gen", None)
    return generator is None or type(generator) in FUSED_FORMS


_REGISTRY: tuple[Acceleration, ...] = (
    Acceleration("extractor.conv_bn_relu", ConvBNReLU, FastConvBNReLU, _extractor),
    Acceleration("extractor.layout", UnaryExtractor, FastUnaryExtractor, _extractor),
    Acceleration("cost_volume.fused", CostVolume, FusedCostVolume, _cpu_float32, _has_fused_form),
    Acceleration("context.channels_last", AdaptiveContext, FastAdaptiveContext, _cpu_float32),
    Acceleration("update.fast_conv", PanoConv2d, FastPanoConv2d, _cpu_float32),
    Acceleration("update.fused_gru_gates", ConvGRU, FastConvGRU, _cpu_float32),
)


def registered() -> list[Acceleration]:
    """Every acceleration the package has."""
    return list(_REGISTRY)


def _model_device_dtype(model: nn.Module) -> tuple[torch.device, torch.dtype]:
    for p in model.parameters():
        return p.device, p.dtype
    return torch.device("cpu"), torch.float32


def accelerate(model: nn.Module, backend: str = "auto", device: torch.device | str | None = None,
               dtype: torch.dtype | None = None) -> list[str]:
    """Apply the accelerations of ``backend`` to every submodule of ``model`` (itself included) whose type is exactly
    an acceleration's target, after undoing any applied before; return the names applied (sorted, each once).

    Args:
        model: a network built from :mod:`romnistereo.model` components (any module tree).
        backend: 'auto' (every acceleration that supports the device and dtype) or 'reference' (none).
        device, dtype: where the model runs (default: those of its parameters). Call again after moving the model
            to another device: the accelerations are chosen for one device.
    """
    if backend not in BACKENDS:
        raise ValueError(f"model.backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    default_device, default_dtype = _model_device_dtype(model)
    device = torch.device(device) if device is not None else default_device
    dtype = dtype or default_dtype
    originals = {acc.replacement: acc.target for acc in _REGISTRY}
    for module in model.modules():
        original = originals.get(type(module))
        if original is not None:
            module.__class__ = original
    if backend == "reference":
        return []
    active = {acc.target: acc for acc in _REGISTRY if acc.supports(device, dtype)}
    applied = set()
    for module in model.modules():
        acc = active.get(type(module))
        if acc is not None and (acc.applies is None or acc.applies(module, model)):
            module.__class__ = acc.replacement
            applied.add(acc.name)
    if getattr(model, "precision", None) == "bf16" and device.type == "cpu" and not native_bf16_cpu():
        warnings.warn("precision='bf16' on a CPU without native bf16 units (AVX512-BF16/AMX): oneDNN emulates it and "
                      "it is much slower than fp32 here", RuntimeWarning, stacklevel=2)
    return sorted(applied)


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


__all__ = ["BACKENDS", "Acceleration", "accelerate", "applied_accelerations", "native_bf16_cpu", "registered"]
