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

from pathlib import Path

import hydra
from omegaconf import DictConfig, ListConfig, OmegaConf

from romnistereo.apps.common import (
    config_path,
    guard_outputs,
    load_from_config,
    register_resolvers,
    report_errors,
    require,
)
from romnistereo.formats import DataFileError
from romnistereo.inference import InferenceError, check_frames_exist, config_frames, output_paths, predict_frames
from romnistereo.visualize import DEFAULT_MAX_DEPTH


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
    written = predict_frames(net, spec, input_dir, frames, out_dir, cfg.paths.cache_dir,
                             batch_size=cfg.get("batch_size", 1), num_workers=cfg.get("num_workers"),
                             max_depth=float(cfg.get("max_depth") or DEFAULT_MAX_DEPTH))
    print(f"predicted {len(frames)} frame(s) of {input_dir} -> {out_dir}")
    return written


def main() -> None:
    """Console entry point (``romni-predict``)."""
    register_resolvers()
    task = report_errors("romni-predict")(run)
    hydra.main(version_base="1.3", config_path=config_path(), config_name="predict")(task)()


if __name__ == "__main__":
    main()
