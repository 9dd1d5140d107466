"""The network of a run's ``model`` config: the reference network built from it, with the training memory of
``model.recompute`` (:func:`romnistereo.accel.recompute.recompute`), and the backend that chooses its
accelerations (``model.backend``, applied by :func:`romnistereo.accel.accelerate` once the device is known)."""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any

from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from torch import nn

from romnistereo.accel import BACKENDS
from romnistereo.accel.recompute import DEFAULT_LEVEL, RECOMPUTE_LEVELS, check_level, recompute


def recompute_level_of(cfg: dict[str, Any]) -> str:
    """Pop the training-memory keys of a ``model`` config and return its level: ``recompute``, or the level the
    deprecated booleans of older run configs meant (``checkpoint_updates``: 'all', else ``recompute_cheap``: 'cheap'
    or 'none'), with a DeprecationWarning.

    Raises:
        ValueError: a key with a value it cannot have, named.
    """
    level = cfg.pop("recompute", DEFAULT_LEVEL)
    old = {name: cfg.pop(name) for name in ("checkpoint_updates", "recompute_cheap") if name in cfg}
    for name, flag in old.items():
        if flag is not None and not isinstance(flag, bool):
            raise ValueError(f"model.{name} must be true or false, got {flag!r}")
    if any(flag is not None for flag in old.values()):
        level = "all" if old.get("checkpoint_updates") else "cheap" if old.get("recompute_cheap") else "none"
        warnings.warn(f"model.checkpoint_updates and model.recompute_cheap are deprecated: use model.recompute={level} "
                      f"instead (one of {', '.join(RECOMPUTE_LEVELS)})", DeprecationWarning, stacklevel=3)
    return check_level(level)


def build_network(net_cfg: Mapping[str, Any] | DictConfig, **overrides: Any) -> tuple[nn.Module, str]:
    """``(network, backend)`` of a ``model`` config: ``instantiate`` of every key but ``backend`` and the training
    memory keys (with ``overrides`` as keyword arguments), at the training memory level of
    :func:`recompute_level_of`, and ``backend`` ('auto' where the config has none, as in older runs).

    Raises:
        ValueError: ``model.backend`` is not one of :data:`romnistereo.accel.BACKENDS`, or ``model.recompute``
            not one of :data:`~romnistereo.accel.recompute.RECOMPUTE_LEVELS`.
    """
    cfg = OmegaConf.to_container(net_cfg, resolve=True) if isinstance(net_cfg, DictConfig) else dict(net_cfg)
    backend = str(cfg.pop("backend", "auto"))
    if backend not in BACKENDS:
        raise ValueError(f"model.backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    level = recompute_level_of(cfg)
    return recompute(instantiate(cfg, **overrides), level), backend
