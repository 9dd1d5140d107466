"""What ``romni-eval`` and ``romni-predict`` share: loading a network for inference, the sweep it was trained with,
and the guards and error reporting of the two apps.

Checkpoints are either ours (a Lightning ``.ckpt``: the network config in ``hyper_parameters.net``, the training
data's sizes in ``hyper_parameters.data_spec``, weights under ``state_dict`` as ``net.*``), a run folder holding one
(``<run>/checkpoints/last.ckpt``), or an official ``.pth`` (which records no panorama size: 160 x 640 and
``net_opts.num_invdepth`` or 192 are assumed, phi 45 deg, as the official ``test.py``).
"""

from __future__ import annotations

import functools
import logging
import os
import pickle
import sys
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TypeVar

import torch
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException
from torch import nn

from romnistereo.accel import BACKENDS, accelerate
from romnistereo.data.io import DataFileError
from romnistereo.data.loading import default_num_workers
from romnistereo.data.omnimvs import OmniMVSOptions
from romnistereo.geometry import ConfigError, SweepSpec, load_rig
from romnistereo.model.official import (
    CheckpointMismatchError,
    build_model_from_checkpoint,
    load_state_dict_checked,
)
from romnistereo.training.lineage import RunFolderError, read_lightning_state, resolve_checkpoint
from romnistereo.training.network import build_network

log = logging.getLogger(__name__)

#: What an official checkpoint is assumed to have been trained with (the paper's and the official test.py's).
OFFICIAL_EQUIRECT_SIZE = (160, 640)
OFFICIAL_PHI_DEG = 45.0

T = TypeVar("T")


class InferenceError(ValueError):
    """A request the inference apps cannot serve (missing argument, bad size); the message says what to pass."""


class OutputExistsError(FileExistsError):
    """An output that would overwrite earlier results; the message names the files and ``overwrite=true``."""


#: Errors of the user's input: the apps print the message alone (no traceback) and exit with status 2.
USER_ERRORS: tuple[type[BaseException], ...] = (
    InferenceError,
    OutputExistsError,
    RunFolderError,
    DataFileError,
    ConfigError,
    CheckpointMismatchError,
)


@dataclass(frozen=True)
class InferenceSpec:
    """The sweep a network runs with.

    Attributes:
        equirect_size: ``(H, W)`` of the output panorama (px).
        num_invdepth: ``N`` swept inverse depths.
        phi_deg: latitude range +-phi_deg (deg).
        use_rgb: the network takes three input channels.
        num_downsample: the network's ``2**k`` grid resolution factor.
        iters: recurrent iterations used for inference.
        source: ``'lightning'`` or ``'official'``.
    """

    equirect_size: tuple[int, int]
    num_invdepth: int
    phi_deg: float
    use_rgb: bool
    num_downsample: int = 1
    iters: int = 12
    source: str = "lightning"

    @property
    def sweep_spec(self) -> SweepSpec:
        return SweepSpec(equirect_size=self.equirect_size, num_invdepth=self.num_invdepth, phi_deg=self.phi_deg,
                         num_downsample=self.num_downsample)


def config_frames(root: Path) -> tuple[int, ...]:
    """Frames ``dataset.start..end`` (step ``dataset.step``) of a folder's ``config.yaml``."""
    rig = load_rig(root)
    ds = rig.dataset
    try:
        start, step, end = int(ds.get("start", 1)), int(ds.get("step", 1)), int(ds["end"])
    except (KeyError, TypeError, ValueError) as err:
        raise ConfigError(f"{root / 'config.yaml'}: needs integer 'dataset.start', 'dataset.step' and 'dataset.end'") from err
    return tuple(range(start, end + 1, max(step, 1)))


def options_for(spec: InferenceSpec, require_gt: bool, return_raw: bool = False) -> OmniMVSOptions:
    """Dataset options of an inference sweep (never augmented)."""
    return OmniMVSOptions(equirect_size=spec.equirect_size, num_invdepth=spec.num_invdepth, phi_deg=spec.phi_deg,
                          num_downsample=spec.num_downsample, use_rgb=spec.use_rgb, augment=False,
                          require_gt=require_gt, return_raw=return_raw)


def resolve_device(device: str | torch.device | None) -> torch.device:
    """``None`` / ``'auto'``: CUDA when available, else CPU; otherwise the named device."""
    if device is None or str(device).lower() in ("", "auto", "none", "null"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InferenceError(f"device={device} was asked for but CUDA is not available here; use device=cpu")
    return dev


def _size(value: Any, what: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in value)
    except (TypeError, ValueError) as err:
        raise InferenceError(f"{what} must be [H, W], got {value!r}") from err
    return h, w


def _load_lightning(path: Path, device: torch.device) -> tuple[nn.Module, InferenceSpec]:
    state, hparams = read_lightning_state(path)
    net_cfg = hparams.get("net")
    if not isinstance(net_cfg, dict) or "_target_" not in net_cfg:
        raise CheckpointMismatchError(
            f"{path}: the checkpoint's hyper-parameters hold no network config ('net' with '_target_'); "
            "it was not written by romni-train (RomniStereoModule)"
        )
    net, _ = build_network(net_cfg)
    load_state_dict_checked(net, state, str(path))
    data_spec = dict(hparams.get("data_spec") or {})
    spec = InferenceSpec(
        equirect_size=_size(data_spec.get("equirect_size", OFFICIAL_EQUIRECT_SIZE), f"{path}: data_spec.equirect_size"),
        num_invdepth=int(data_spec.get("num_invdepth", net.num_invdepth)),
        phi_deg=float(data_spec.get("phi_deg", OFFICIAL_PHI_DEG)),
        use_rgb=bool(data_spec.get("use_rgb", net.use_rgb)),
        num_downsample=int(net.num_downsample),
        iters=int(hparams.get("eval_iters", net.iters)),
        source="lightning",
    )
    return net.to(device), spec


def _load_official(path: Path, device: torch.device) -> tuple[nn.Module, InferenceSpec]:
    net = build_model_from_checkpoint(path, map_location=device)
    spec = InferenceSpec(
        equirect_size=OFFICIAL_EQUIRECT_SIZE,
        # model_kwargs_from_net_opts already fell back to 192 where net_opts has no num_invdepth.
        num_invdepth=int(net.num_invdepth),
        phi_deg=OFFICIAL_PHI_DEG,
        use_rgb=bool(net.use_rgb),
        num_downsample=int(net.num_downsample),
        iters=int(net.iters),
        source="official",
    )
    return net, spec


def _readable(loader: Callable[[Path, torch.device], T], path: Path, device: torch.device) -> T:
    """Call ``loader``; a file torch cannot read at all becomes a :class:`CheckpointMismatchError` naming it."""
    try:
        return loader(path, device)
    except CheckpointMismatchError:
        raise
    except (pickle.UnpicklingError, EOFError, RuntimeError, ValueError, AttributeError) as err:
        raise CheckpointMismatchError(
            f"{path}: not a readable RomniStereo checkpoint ({type(err).__name__}: {err})"
        ) from err


def _load_checkpoint(path: Path, device: torch.device) -> tuple[nn.Module, InferenceSpec]:
    """Official by the ``.pth`` name; ours otherwise, falling back to the official layout for other names."""
    if path.suffix == ".pth":
        return _readable(_load_official, path, device)
    try:
        return _readable(_load_lightning, path, device)
    except CheckpointMismatchError as ours:
        if path.suffix == ".ckpt":
            raise
        try:
            return _readable(_load_official, path, device)
        except CheckpointMismatchError:
            raise ours from None


def load_for_inference(
    ckpt_path: str | os.PathLike,
    device: str | torch.device | None = None,
    iters: int | None = None,
    equirect_size: Sequence[int] | None = None,
    num_invdepth: int | None = None,
    phi_deg: float | None = None,
    backend: str = "auto",
) -> tuple[nn.Module, InferenceSpec]:
    """Build the network of a checkpoint, load its weights, and say which sweep it runs with.

    Args:
        ckpt_path: our ``.ckpt``, a run folder (its ``checkpoints/last.ckpt``) or an official ``.pth``.
        device: see :func:`resolve_device` (CUDA when available unless ``'cpu'``).
        iters: recurrent iterations (default: the checkpoint's evaluation iterations).
        equirect_size, num_invdepth, phi_deg: overrides of the sweep the checkpoint was trained with. The weights
            do not depend on them; the network's ``num_invdepth`` (its output clamp) is set to the requested N.
        backend: 'auto' (the accelerations of :mod:`romnistereo.accel` for the device) or 'reference'.

    Returns:
        ``(net, spec)``: the network in eval mode on ``device`` (``net.iters`` set to ``spec.iters``) and the
        :class:`InferenceSpec` (``equirect_size``, ``num_invdepth``, ``phi_deg``, ``use_rgb``, ...).

    Raises:
        RunFolderError: no checkpoint at ``ckpt_path``.
        CheckpointMismatchError: the file is not a checkpoint of this network.
    """
    if backend not in BACKENDS:
        raise InferenceError(f"model.backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    dev = resolve_device(device)
    path = resolve_checkpoint(ckpt_path)
    net, spec = _load_checkpoint(path, dev)
    updates: dict[str, Any] = {}
    if equirect_size is not None:
        updates["equirect_size"] = _size(equirect_size, "data.equirect_size")
    if num_invdepth is not None:
        updates["num_invdepth"] = int(num_invdepth)
    if phi_deg is not None:
        updates["phi_deg"] = float(phi_deg)
    if iters is not None:
        if int(iters) < 1:
            raise InferenceError(f"model.iters must be >= 1, got {iters}")
        updates["iters"] = int(iters)
    if updates.get("num_invdepth", spec.num_invdepth) != spec.num_invdepth:
        log.warning("%s was trained with num_invdepth=%d; running it with %d", path, spec.num_invdepth,
                    updates["num_invdepth"])
    spec = replace(spec, **updates)
    try:
        spec.sweep_spec  # noqa: B018 - validates the sizes' divisibility before any data is read
    except ValueError as err:
        raise InferenceError(str(err)) from err
    net.num_invdepth = spec.num_invdepth  # the test-mode clamp to [0, N-1] must use the sweep actually run
    net.iters = spec.iters
    net.eval()
    accelerations = accelerate(net, backend, dev)
    log.info("loaded %s (%s): panorama %dx%d, N=%d, phi=%g, rgb=%s, iters=%d, device %s, accelerations %s", path,
             spec.source, *spec.equirect_size, spec.num_invdepth, spec.phi_deg, spec.use_rgb, spec.iters, dev,
             ", ".join(accelerations) or "none")
    return net, spec


def load_from_config(cfg: DictConfig) -> tuple[nn.Module, InferenceSpec]:
    """:func:`load_for_inference` with the apps' keys: ``ckpt_path``, ``device``, ``model.iters`` and the
    ``data.equirect_size`` / ``data.num_invdepth`` / ``data.phi_deg`` overrides (null: the checkpoint's)."""
    return load_for_inference(
        require(cfg, "ckpt_path", "a run folder, one of our .ckpt files or an official .pth"),
        device=cfg.get("device"),
        iters=OmegaConf.select(cfg, "model.iters", default=None),
        equirect_size=OmegaConf.select(cfg, "data.equirect_size", default=None),
        num_invdepth=OmegaConf.select(cfg, "data.num_invdepth", default=None),
        phi_deg=OmegaConf.select(cfg, "data.phi_deg", default=None),
        backend=str(OmegaConf.select(cfg, "model.backend", default="auto")),
    )


def require(cfg: DictConfig, key: str, what: str) -> Any:
    """``cfg[key]``, or an :class:`InferenceError` saying how to pass it when it is missing (``???``) or null."""
    if OmegaConf.is_missing(cfg, key) or cfg.get(key) in (None, ""):
        raise InferenceError(f"{key} is required: pass {key}=<{what}> on the command line")
    return cfg[key]


def guard_outputs(paths: Iterable[Path], overwrite: bool) -> None:
    """Refuse to replace existing result files unless ``overwrite``."""
    existing = [p for p in paths if p.exists()]
    if existing and not overwrite:
        shown = ", ".join(str(p) for p in existing[:5]) + (f" (+{len(existing) - 5} more)" if len(existing) > 5 else "")
        raise OutputExistsError(
            f"{len(existing)} output file(s) already exist: {shown}; pick another output_dir or pass overwrite=true "
            "to replace them"
        )


def num_loader_workers(value: int | None) -> int:
    """DataLoader processes: the value given, else :func:`~romnistereo.data.loading.default_num_workers` (the CPUs
    this process may use, ``SLURM_CPUS_PER_TASK`` under SLURM)."""
    return default_num_workers() if value is None else max(0, int(value))


def report_errors(prog: str) -> Callable[[Callable[..., T]], Callable[..., T]]:
    """Decorate an app's Hydra task: user errors print ``prog: error: message`` (no traceback) and exit 2.

    Hydra would otherwise print its own partial traceback; ``HYDRA_FULL_ERROR=1`` still shows everything.
    """

    def wrap(fn: Callable[..., T]) -> Callable[..., T]:
        @functools.wraps(fn)
        def inner(*args: Any, **kwargs: Any) -> T:
            try:
                return fn(*args, **kwargs)
            except (*USER_ERRORS, OmegaConfBaseException, HydraException) as err:
                if os.environ.get("HYDRA_FULL_ERROR") == "1":
                    raise
                print(f"{prog}: error: {err}", file=sys.stderr)
                raise SystemExit(2) from err

        return inner

    return wrap
