"""A trained network for inference: the network of a checkpoint and the sweep it runs with, its OmniMVS metrics
over a dataset (``romni-eval``) and its per-frame prediction files (``romni-predict``).

Checkpoints are either ours (a Lightning ``.ckpt``: the network config in ``hyper_parameters.net``, the training
data's sizes in ``hyper_parameters.data_spec``, weights under ``state_dict`` as ``net.*``), a run folder holding one
(``<run>/checkpoints/last.ckpt``), or an official ``.pth`` (which records no panorama size: 160 x 640 and
``net_opts.num_invdepth`` or 192 are assumed, phi 45 deg, as the official ``test.py``).
"""

from __future__ import annotations

import logging
import os
import pickle
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader

from romnistereo.accel import BACKENDS, accelerate
from romnistereo.data.datamodule import collate
from romnistereo.data.loading import default_num_workers
from romnistereo.data.omnimvs import DEFAULT_GT_FMT, OmniMVSDataset, OmniMVSOptions
from romnistereo.data.splits import format_frames
from romnistereo.formats import DataFileError, write_image, write_invdepth
from romnistereo.geometry import ConfigError, InvDepthScale, SweepSpec, load_or_build_sweep_grids, load_rig
from romnistereo.metrics import OmniMVSMetrics
from romnistereo.model.official import (
    CheckpointMismatchError,
    build_model_from_checkpoint,
    load_state_dict_checked,
)
from romnistereo.training.lineage import read_lightning_state, resolve_checkpoint
from romnistereo.training.network import build_network
from romnistereo.visualize import DEFAULT_MAX_DEPTH, colorize_invdepth, point_cloud, render_panorama, write_ply

log = logging.getLogger(__name__)

#: What an official checkpoint is assumed to have been trained with (the paper's and the official test.py's).
OFFICIAL_EQUIRECT_SIZE = (160, 640)
OFFICIAL_PHI_DEG = 45.0

T = TypeVar("T")


class InferenceError(ValueError):
    """A request the inference apps cannot serve (missing argument, bad size); the message says what to pass."""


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


def num_loader_workers(value: int | None) -> int:
    """DataLoader processes: the value given, else :func:`~romnistereo.data.loading.default_num_workers` (the CPUs
    this process may use, ``SLURM_CPUS_PER_TASK`` under SLURM)."""
    return default_num_workers() if value is None else max(0, int(value))


def folder_dataset(root: str | os.PathLike, spec: InferenceSpec) -> tuple[str, OmniMVSDataset]:
    """``(folder name, dataset)`` of every frame of an OmniMVS-layout folder that has a GT file.

    Raises:
        DataFileError: no such folder, or no frame with GT (the message names the GT folder looked in).
    """
    path = Path(root).expanduser()
    if not path.is_dir():
        raise DataFileError(f"{path}: input_dir is not a folder; pass a dataset folder holding config.yaml")
    if not (path / "config.yaml").is_file():
        raise DataFileError(f"{path / 'config.yaml'}: not found; input_dir must be an OmniMVS-layout folder")
    rig = load_rig(path)
    gt_fmt = str(rig.dataset.get("gt_depth_fmt", DEFAULT_GT_FMT))
    width = spec.equirect_size[1]
    frames = config_frames(path)
    with_gt = [f for f in frames if (path / (gt_fmt % (width, f))).is_file()]
    if not with_gt:
        present = sorted(p.name for p in path.glob("omnidepth_gt_*") if p.is_dir())
        hint = f" (found {', '.join(present)}: set data.equirect_size=[H,W] to match)" if present else ""
        raise DataFileError(
            f"{path}: no ground-truth file for any of its frames {format_frames(frames)} (looked for "
            f"{path / (gt_fmt % (width, frames[0] if frames else 0))} and the like){hint}; romni-eval needs GT, "
            "romni-predict runs without"
        )
    name = path.resolve().name
    return name, OmniMVSDataset(path, with_gt, options_for(spec, require_gt=True), name=name)


@torch.no_grad()
def evaluate(
    net: nn.Module, dataset: OmniMVSDataset, spec: InferenceSpec, cache_dir: str | os.PathLike | None,
    batch_size: int = 1, num_workers: int | None = 0,
) -> dict[str, float]:
    """The OmniMVS metrics of ``net`` over every frame of ``dataset`` (percent; see :class:`OmniMVSMetrics`)."""
    device = next(net.parameters()).device
    grids = dataset.sweep_grids(cache_dir).to(device)
    metric = OmniMVSMetrics(spec.num_invdepth)
    workers = num_loader_workers(num_workers)
    loader = DataLoader(dataset, batch_size=max(1, int(batch_size)), shuffle=False, num_workers=workers,
                        collate_fn=collate, pin_memory=device.type == "cuda")
    for i, batch in enumerate(loader):
        pred = net(batch["images"].to(device, non_blocking=True), grids, iters=spec.iters, test_mode=True)
        metric.update(pred[:, 0].cpu(), batch["gt"], batch["valid"])
        log.info("%s: %d / %d frames", dataset.name, min((i + 1) * loader.batch_size, len(dataset)), len(dataset))
    return {k: float(v) for k, v in metric.compute().items()}


#: Per-frame output names, formatted with the frame number.
OUTPUT_PATTERNS = ("{frame:05d}_invdepth.tiff", "{frame:05d}_invdepth.png", "{frame:05d}_pano.png", "{frame:05d}.ply")


def output_paths(out_dir: Path, frame: int) -> list[Path]:
    """The four files written for ``frame`` (order of :data:`OUTPUT_PATTERNS`)."""
    return [out_dir / p.format(frame=frame) for p in OUTPUT_PATTERNS]


def check_frames_exist(root: Path, frames: Sequence[int]) -> None:
    """Every requested frame must have its four images; the error names the missing frames and a file of each."""
    rig = load_rig(root)
    img_fmt = str(rig.dataset["img_fmt"])
    missing: list[int] = []
    example: list[str] = []
    for f in frames:
        absent = [root / (img_fmt % (cam, f)) for cam in range(1, 5) if not (root / (img_fmt % (cam, f))).is_file()]
        if absent:
            missing.append(f)
            if len(example) < 3:
                example.append(str(absent[0]))
    if missing:
        try:
            known = format_frames(config_frames(root))
        except Exception:  # noqa: BLE001 - only for the hint
            known = "?"
        raise DataFileError(
            f"{root}: frame(s) {format_frames(missing)} not found (no {', '.join(example)}); the folder's config.yaml "
            f"lists frames {known} with images '{img_fmt}'"
        )


@torch.no_grad()
def predict_frames(net: nn.Module, spec: InferenceSpec, input_dir: Path, frames: Sequence[int], out_dir: Path,
                   cache_dir: str | os.PathLike | None, batch_size: int = 1, num_workers: int | None = 0,
                   max_depth: float = DEFAULT_MAX_DEPTH) -> list[Path]:
    """Write the four files of :data:`OUTPUT_PATTERNS` for every frame of ``input_dir`` in ``frames``; the files.

    ``max_depth`` (m) bounds the point cloud; the sweep grids of the folder's rig are cached under ``cache_dir``.
    """
    device = next(net.parameters()).device
    ds = OmniMVSDataset(input_dir, list(frames), options_for(spec, require_gt=False, return_raw=True),
                        name=input_dir.resolve().name)
    grids = load_or_build_sweep_grids(ds.rig, ds.spec, cache_dir).to(device)
    scale = InvDepthScale(spec.num_invdepth, ds.rig.min_depth)
    loader = DataLoader(ds, batch_size=max(1, int(batch_size)), shuffle=False, collate_fn=collate,
                        num_workers=num_loader_workers(num_workers), pin_memory=device.type == "cuda")
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for batch in loader:
        index = net(batch["images"].to(device, non_blocking=True), grids, iters=spec.iters, test_mode=True)
        for i, frame in enumerate(batch["frame"]):
            frame = int(frame)
            tiff, png, pano_png, ply = output_paths(out_dir, frame)
            invdepth = scale.to_invdepth(index[i, 0].double().cpu().numpy()).astype(np.float32)  # [H, W] 1/m
            write_invdepth(tiff, invdepth)
            write_image(png, colorize_invdepth(invdepth, scale.max_invdepth))
            pano = render_panorama(batch["raw_images"][i].numpy(), invdepth, ds.rig, spec.phi_deg)
            write_image(pano_png, pano)
            points, colors = point_cloud(invdepth, pano, spec.phi_deg, max_depth=max_depth)
            write_ply(ply, points, colors)
            written += [tiff, png, pano_png, ply]
            log.info("frame %d: %d points -> %s", frame, len(points), out_dir)
    return written
