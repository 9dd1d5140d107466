"""The network of a run's ``model`` config: the reference network built from it, and the backend that chooses its
accelerations (``model.backend``, applied by :func:`romnistereo.accel.accelerate` once the device is known)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from torch import nn

from romnistereo.accel import BACKENDS


def build_network(net_cfg: Mapping[str, Any] | DictConfig, **overrides: Any) -> tuple[nn.Module, str]:
    """``(network, backend)`` of a ``model`` config: ``instantiate`` of every key but ``backend`` (with
    ``overrides`` as keyword arguments), and ``backend`` ('auto' where the config has none, as in older runs).

    Raises:
        ValueError: ``model.backend`` is not one of :data:`romnistereo.accel.BACKENDS`.
    """
    cfg = OmegaConf.to_container(net_cfg, resolve=True) if isinstance(net_cfg, DictConfig) else dict(net_cfg)
    backend = str(cfg.pop("backend", "auto"))
    if backend not in BACKENDS:
        raise ValueError(f"model.backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    return instantiate(cfg, **overrides), backend
