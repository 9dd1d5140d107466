"""The one seam between the reference network and its accelerations (filled in by the accelerated components)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import nn

BACKENDS = ("auto", "reference")


@dataclass(frozen=True)
class Acceleration:
    """A drop-in for one exact component type: ``replacement`` subclasses ``target`` and changes only how its forward
    is computed (same inputs, outputs, parameters and gradients). ``supports(device, dtype)`` says where it runs."""

    name: str
    target: type[nn.Module]
    replacement: type[nn.Module]
    supports: Callable[[torch.device, torch.dtype], bool]


def registered() -> list[Acceleration]:
    """Every acceleration the package has."""
    return []


def accelerate(model: nn.Module, backend: str = "auto", device: torch.device | str | None = None,
               dtype: torch.dtype | None = None) -> list[str]:
    """Apply the accelerations of ``backend`` to every submodule of ``model`` whose type is exactly an acceleration's
    target; return the names applied (sorted). ``device`` / ``dtype`` default to those of the model's parameters."""
    if backend not in BACKENDS:
        raise ValueError(f"model.backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    return []


def applied_accelerations(model: nn.Module) -> list[str]:
    """The names of the accelerations currently applied to ``model`` (sorted)."""
    return []
