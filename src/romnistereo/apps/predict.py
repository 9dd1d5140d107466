"""``romni-predict``: inverse-depth panoramas, rendered panoramas and point clouds for any OmniMVS-layout folder.

    romni-predict ckpt_path=CKPT input_dir=DIR [frames=[1,2]] output_dir=OUT

writes, per frame ``F``: ``OUT/F_invdepth.tiff`` (float32 inverse depth, 1/m, H x W, the official two-page TIFF),
``OUT/F_invdepth.png`` (colour-mapped, near = warm), ``OUT/F_pano.png`` (the panorama textured from the fisheyes
at the predicted depth) and ``OUT/F.ply`` (coloured point cloud, rig frame, m), ``F`` as ``%05d``. No GT is needed.
The calibration is the folder's own ``config.yaml`` (sweep grids cached under ``paths.cache_dir``). The panorama
size, N and phi follow the checkpoint unless ``data.equirect_size=[H,W]``, ``data.num_invdepth=N``,
``data.phi_deg=PHI`` are given; ``model.iters`` sets the iterations. Existing outputs are kept unless
``overwrite=true``.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, ListConfig, OmegaConf
from torch.utils.data import DataLoader

from romnistereo.apps.common import config_path, register_resolvers
from romnistereo.apps.inference import (
    InferenceError,
    config_frames,
    guard_outputs,
    load_from_config,
    num_loader_workers,
    options_for,
    report_errors,
    require,
)
from romnistereo.data.datamodule import collate
from romnistereo.data.omnimvs import OmniMVSDataset
from romnistereo.data.splits import format_frames
from romnistereo.formats import DataFileError, write_image, write_invdepth
from romnistereo.geometry import InvDepthScale, load_or_build_sweep_grids, load_rig
from romnistereo.visualize import DEFAULT_MAX_DEPTH, colorize_invdepth, point_cloud, render_panorama, write_ply

log = logging.getLogger(__name__)

#: Per-frame output names, formatted with the frame number.
OUTPUT_PATTERNS = ("{frame:05d}_invdepth.tiff", "{frame:05d}_invdepth.png", "{frame:05d}_pano.png", "{frame:05d}.ply")


def output_paths(out_dir: Path, frame: int) -> list[Path]:
    """The four files written for ``frame`` (order of :data:`OUTPUT_PATTERNS`)."""
    return [out_dir / p.format(frame=frame) for p in OUTPUT_PATTERNS]


def requested_frames(root: Path, frames: object) -> tuple[int, ...]:
    """``frames`` as a tuple of ints (an int, a list of ints; None = the config's ``start..end``)."""
    if frames is None or (isinstance(frames, str) and frames.strip().lower() == "all"):
        resolved = config_frames(root)
    else:
        if isinstance(frames, (ListConfig, DictConfig)):
            frames = OmegaConf.to_container(frames)
        items = frames if isinstance(frames, (list, tuple)) else [frames]
        try:
            resolved = tuple(int(f) for f in items if not isinstance(f, bool))
        except (TypeError, ValueError) as err:
            raise InferenceError(f"frames must be a frame number or a list of them (e.g. frames=[1,2]), got {frames!r}") from err
        if len(resolved) != len(items):
            raise InferenceError(f"frames must be integers, got {frames!r}")
    if not resolved:
        raise InferenceError(f"{root}: no frames to predict (frames={frames!r})")
    return tuple(dict.fromkeys(resolved))  # drop repeats, keep order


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
def run(cfg: DictConfig) -> list[Path]:
    """Predict every requested frame; return the written files."""
    input_dir = Path(str(require(cfg, "input_dir", "an OmniMVS-layout folder (config.yaml, cam1..cam4)"))).expanduser()
    if not (input_dir / "config.yaml").is_file():
        what = "no such folder" if not input_dir.is_dir() else "no config.yaml in it"
        raise DataFileError(f"{input_dir}: {what}; input_dir must be an OmniMVS-layout folder (config.yaml, cam1..cam4)")
    out_dir = Path(str(require(cfg, "output_dir", "a folder for the results"))).expanduser()
    frames = requested_frames(input_dir, cfg.get("frames"))
    check_frames_exist(input_dir, frames)  # before the network is even loaded
    guard_outputs([p for f in frames for p in output_paths(out_dir, f)], bool(cfg.get("overwrite", False)))

    net, spec = load_from_config(cfg)
    device = next(net.parameters()).device
    ds = OmniMVSDataset(input_dir, list(frames), options_for(spec, require_gt=False, return_raw=True),
                        name=input_dir.resolve().name)
    grids = load_or_build_sweep_grids(ds.rig, ds.spec, cfg.paths.cache_dir).to(device)
    scale = InvDepthScale(spec.num_invdepth, ds.rig.min_depth)
    max_depth = float(cfg.get("max_depth") or DEFAULT_MAX_DEPTH)
    loader = DataLoader(ds, batch_size=max(1, int(cfg.get("batch_size", 1))), shuffle=False, collate_fn=collate,
                        num_workers=num_loader_workers(cfg.get("num_workers")), pin_memory=device.type == "cuda")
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
    print(f"predicted {len(frames)} frame(s) of {input_dir} -> {out_dir}")
    return written


def main() -> None:
    """Console entry point (``romni-predict``)."""
    register_resolvers()
    task = report_errors("romni-predict")(run)
    hydra.main(version_base="1.3", config_path=config_path(), config_name="predict")(task)()


if __name__ == "__main__":
    main()
