"""Published RomniStereo checkpoints (``romnistereo{4,8,32,64}[_ft].pth``).

An official checkpoint is a ``torch.save``'d dict with
``net_state_dict`` (the state_dict of ``nn.DataParallel(ROmniStereo)``, every key prefixed ``module.``)
and ``net_opts`` (an ``easydict.EasyDict`` of network options: base_channel, use_rgb,
encoder_downsample_twice, num_downsample, corr_levels, corr_radius, num_invdepth, mixed_precision, ...),
plus training state we ignore. The official network is our full configuration: OppositeAdaptive with grid
embedding, adaptive context, ``zero_beyond_last_plane=True``.

Loading never executes pickled code and does not need easydict: ``torch.load(weights_only=True)`` with
the pickled name ``easydict.EasyDict`` allow-listed as ``collections.OrderedDict``. (Torch's safe
unpickler only fills exact ``dict``/``OrderedDict``/``Counter`` instances, so a dict subclass of ours
cannot stand in for EasyDict; the options are converted to a plain dict right after loading.)

Key names equal ours except one rename: the official top-level ``state_conv.*`` is our
``context.state_conv.*`` (the adaptive context owns its hidden-state projection).
"""

from __future__ import annotations

import os
import warnings
from collections import OrderedDict
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from romnistereo.model.context import AdaptiveContext
from romnistereo.model.generators import OppositeAdaptive
from romnistereo.model.romnistereo import RomniStereo

DATA_PARALLEL_PREFIX = "module."
# (official prefix, our prefix); applied after stripping the DataParallel prefix.
KEY_RENAMES: tuple[tuple[str, str], ...] = (("state_conv.", "context.state_conv."),)
# net_opts keys that become RomniStereo constructor arguments, with the official train.py defaults.
NET_OPTS_DEFAULTS: dict[str, Any] = {
    "use_rgb": False,
    "encoder_downsample_twice": False,
    "num_downsample": 1,
    "corr_levels": 4,
    "corr_radius": 4,
    "num_invdepth": 192,
    "mixed_precision": False,
}
PathLike = str | os.PathLike[str]


class CheckpointMismatchError(RuntimeError):
    """An official checkpoint does not fit the model it is loaded into."""


def _plain(obj: Any) -> Any:
    """OrderedDict (stand-in for EasyDict) trees -> plain dicts."""
    if isinstance(obj, Mapping):
        return {k: _plain(v) for k, v in obj.items()}
    return obj


def official_to_ours(state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Official key names (with or without ``module.``) -> ours."""
    out: dict[str, Tensor] = {}
    for key, value in state_dict.items():
        if key.startswith(DATA_PARALLEL_PREFIX):
            key = key[len(DATA_PARALLEL_PREFIX) :]
        for theirs, ours in KEY_RENAMES:
            if key.startswith(theirs):
                key = ours + key[len(theirs) :]
                break
        out[key] = value
    return out


def ours_to_official(state_dict: Mapping[str, Tensor], data_parallel: bool = True) -> dict[str, Tensor]:
    """Our key names -> official ones (prefixed ``module.`` when ``data_parallel``, as published)."""
    prefix = DATA_PARALLEL_PREFIX if data_parallel else ""
    out: dict[str, Tensor] = OrderedDict()
    for key, value in state_dict.items():
        for theirs, ours in KEY_RENAMES:
            if key.startswith(ours):
                key = theirs + key[len(ours) :]
                break
        out[prefix + key] = value
    return out


def read_official_checkpoint(
    path: PathLike, map_location: str | torch.device = "cpu"
) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """Read an official checkpoint safely.

    Returns:
        (state_dict with our key names, net_opts as a plain dict).
    """
    with torch.serialization.safe_globals([(OrderedDict, "easydict.EasyDict")]):
        snapshot = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(snapshot, Mapping) or "net_state_dict" not in snapshot:
        raise CheckpointMismatchError(f"{path}: not an official RomniStereo checkpoint (no 'net_state_dict')")
    return official_to_ours(snapshot["net_state_dict"]), _plain(snapshot.get("net_opts", {}))


def model_kwargs_from_net_opts(net_opts: Mapping[str, Any]) -> dict[str, Any]:
    """RomniStereo constructor arguments for the architecture described by official ``net_opts``."""
    if "base_channel" not in net_opts:
        raise KeyError("net_opts has no 'base_channel'")
    kwargs: dict[str, Any] = {"base_channel": int(net_opts["base_channel"])}
    for key, default in NET_OPTS_DEFAULTS.items():
        value = net_opts.get(key, default)
        kwargs[key] = bool(value) if isinstance(default, bool) else int(value)
    return kwargs


def net_opts_from_model(model: RomniStereo) -> dict[str, Any]:
    """Official ``net_opts`` (as a plain dict, which the official code also accepts) for our model."""
    opts: dict[str, Any] = {"base_channel": model.base_channel}
    for key in NET_OPTS_DEFAULTS:
        opts[key] = getattr(model, key)
    opts["fix_bn"] = False
    return opts


def _mismatch_report(expected: Mapping[str, Tensor], given: Mapping[str, Tensor]) -> str:
    missing = sorted(set(expected) - set(given))
    unexpected = sorted(set(given) - set(expected))
    misshaped = [
        f"{k}: checkpoint {tuple(given[k].shape)} vs model {tuple(expected[k].shape)}"
        for k in sorted(set(expected) & set(given))
        if tuple(given[k].shape) != tuple(expected[k].shape)
    ]
    parts = []
    if missing:
        parts.append(f"missing keys ({len(missing)}): {', '.join(missing)}")
    if unexpected:
        parts.append(f"unexpected keys ({len(unexpected)}): {', '.join(unexpected)}")
    if misshaped:
        parts.append(f"mis-shaped keys ({len(misshaped)}): {'; '.join(misshaped)}")
    return "\n".join(parts)


def load_state_dict_checked(model: torch.nn.Module, state_dict: Mapping[str, Tensor], source: str) -> None:
    """Strict load that first reports every missing / unexpected / mis-shaped key (naming ``source``)."""
    report = _mismatch_report(model.state_dict(), state_dict)
    if report:
        raise CheckpointMismatchError(f"checkpoint {source} does not fit the model:\n{report}")
    model.load_state_dict(state_dict, strict=True)


def load_official_weights(
    model: RomniStereo, path: PathLike, map_location: str | torch.device = "cpu"
) -> dict[str, Any]:
    """Load an official checkpoint into an already configured model (strict).

    Raises :class:`CheckpointMismatchError` naming the missing, unexpected and mis-shaped keys and the
    path when the checkpoint does not fit (e.g. another base_channel, another volume generator).
    Warns when ``net_opts`` disagree with the model on options that do not show in the weights
    (num_invdepth). Returns the checkpoint's net_opts.
    """
    state, net_opts = read_official_checkpoint(path, map_location)
    load_state_dict_checked(model, state, os.fspath(path))
    if "num_invdepth" in net_opts and int(net_opts["num_invdepth"]) != model.num_invdepth:
        warnings.warn(
            f"{path} was trained with num_invdepth={net_opts['num_invdepth']}, the model uses {model.num_invdepth}",
            stacklevel=2,
        )
    return net_opts


def build_model_from_checkpoint(
    path: PathLike, map_location: str | torch.device = "cpu", **overrides: Any
) -> RomniStereo:
    """Build the official full model described by a checkpoint's net_opts and load its weights.

    ``overrides`` are further RomniStereo arguments that do not change the weights' layout
    (e.g. ``iters``, ``seam_padding``, ``mixed_precision``).
    """
    state, net_opts = read_official_checkpoint(path, map_location)
    kwargs = model_kwargs_from_net_opts(net_opts)
    c = kwargs["base_channel"]
    kwargs.update(
        volume_generator=OppositeAdaptive(c, grid_embedding=True),
        context=AdaptiveContext(c, 2 * c, zero_beyond_last_plane=True),
        zero_beyond_last_plane=True,
    )
    kwargs.update(overrides)
    model = RomniStereo(**kwargs)
    load_state_dict_checked(model, state, os.fspath(path))
    return model.to(map_location)


def save_official_checkpoint(model: RomniStereo, path: PathLike) -> None:
    """Write our model in the official layout (``module.`` keys; net_opts as a plain dict, which the
    official ``ROmniStereo(net_opts)`` accepts) so the official scripts can evaluate it."""
    torch.save(
        {"net_state_dict": ours_to_official(model.state_dict()), "net_opts": net_opts_from_model(model)},
        path,
    )
