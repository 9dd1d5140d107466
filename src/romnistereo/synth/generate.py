"""Writing a synthetic dataset folder in the OmniMVS layout (the Python API behind ``romni-synth``).

Layout (what the official OmniMVS / RomniStereo loaders read unchanged)::

    DIR/config.yaml                 OmniMVS keys + a ``synthetic:`` section (preset, seed, splits, ...)
    DIR/mask1.png .. mask4.png      uint8 grey, 255 outside the FoV (the config's ``invalid_mask``)
    DIR/cam1 .. cam4/%05d.png       RGB uint8 fisheye images (``dataset.img_fmt = cam%d/%05d.png``)
    DIR/omnidepth_gt_<W>/%05d.tiff  ground truth: uint8 RGB thumbnail page, then the float32 [W/2, W] inverse depth

Frames are numbered from 1. Output is deterministic: the same arguments give byte-identical files whatever the
number of workers (each frame is seeded from (seed, family, frame), and the renderer is bit-stable).
"""

from __future__ import annotations

import multiprocessing
import re
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from romnistereo.formats import CONFIG_FILE, GT_DIR_FMT, IMG_FMT, MASK_FMT, write_image, write_invdepth
from romnistereo.geometry.rig import Rig, load_rig, parse_rig
from romnistereo.synth.render import RigRenderer
from romnistereo.synth.scenes import PRESETS, make_scene

#: Recorded in ``synthetic.generator_version``; bump whenever a change alters any written byte.
GENERATOR_VERSION = "1.3"
#: Default image scale: 768x800 -> 192x200, the CPU training size.
DEFAULT_SCALE = 0.25
#: Name of the calibration embedded in the package (the real urban rig of the Sunny/Cloudy/Sunset datasets).
URBAN = "urban"
#: Surfaces must stay this much farther from the rig centre than the farthest camera.
CAMERA_CLEARANCE = 0.2


class OutputDirError(RuntimeError):
    """The output folder cannot be written (foreign content, or an existing dataset without ``overwrite``)."""


@dataclass(frozen=True)
class GenerationResult:
    """What :func:`generate_dataset` wrote: the folder, the number of frames, the wall time (s)."""

    path: Path
    frames: int
    seconds: float

    @property
    def frames_per_second(self) -> float:
        return self.frames / max(self.seconds, 1e-9)


def load_calibration(calib: str | Path = URBAN) -> Rig:
    """The rig for ``--calib``: ``"urban"`` (embedded) or a path to an OmniMVS ``config.yaml`` (or its folder)."""
    if str(calib) == URBAN:
        res = resources.files("romnistereo.synth") / "rigs" / "urban.yaml"
        return parse_rig(yaml.safe_load(res.read_text()), Path(str(res)))
    return load_rig(calib)


def default_gt_width(scale: float) -> int:
    """Ground-truth width: 640 * scale rounded to a multiple of 32, at least 256 (0.25 -> 256, 0.5 -> 320, 1 -> 640)."""
    return max(256, 32 * int(round(20.0 * scale)))


def split_frames(frames: int) -> dict[str, list[list[int]]]:
    """Inclusive frame ranges: train = the first 80 % (floor), test = the rest; at least one test frame if N >= 2."""
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    n_train = frames if frames == 1 else min(frames - 1, max(1, (4 * frames) // 5))
    test = [[n_train + 1, frames]] if n_train < frames else []
    return {"train": [[1, n_train]], "test": test}


def read_synthetic_meta(path: str | Path) -> dict[str, Any] | None:
    """The ``synthetic:`` section of ``path/config.yaml`` if ``path`` is a romni-synth output, else None."""
    cfg = Path(path) / CONFIG_FILE
    if not cfg.is_file():
        return None
    try:
        doc = yaml.safe_load(cfg.read_text())
    except (yaml.YAMLError, UnicodeDecodeError, OSError):
        return None
    if isinstance(doc, dict) and isinstance(doc.get("synthetic"), dict):
        return doc["synthetic"]
    return None


def _check_output_dir(out: Path, overwrite: bool) -> bool:
    """Raise :class:`OutputDirError` unless ``out`` may be written; True if it holds an old output to replace."""
    if out.exists() and not out.is_dir():
        raise OutputDirError(f"{out}: exists and is not a folder; choose another output folder")
    if not out.exists() or not any(out.iterdir()):
        return False
    if read_synthetic_meta(out) is None:
        raise OutputDirError(
            f"{out}: folder is not empty and is not a romni-synth output (no config.yaml with a 'synthetic:' key); "
            "refusing to write into it; choose an empty or new folder"
        )
    if not overwrite:
        raise OutputDirError(f"{out}: already holds a romni-synth dataset; pass --overwrite to replace its frames")
    return True


def _remove_old_output(out: Path) -> None:
    """Delete what an earlier run wrote (and the official loader's stale lookup tables); keep anything else."""
    for entry in out.iterdir():
        name = entry.name
        if entry.is_dir() and (re.fullmatch(r"cam\d+", name) or name.startswith("omnidepth_gt_")):
            shutil.rmtree(entry)
        elif entry.is_file() and (name == CONFIG_FILE or re.fullmatch(r"mask\d+\.png", name)
                                  or re.fullmatch(r"lt_\(.*\)\.hwd", name)):
            entry.unlink()


def _config_document(rig: Rig, min_depth: float, meta: dict[str, Any]) -> dict[str, Any]:
    dataset = {"img_fmt": IMG_FMT, "lut_fmt": "lt_(%d,%d,%d).hwd", "start": 1, "step": 1, "end": meta["frames"]}
    doc = Rig(rig.cameras, min_depth, dataset).to_config()
    for i, cam in enumerate(doc["cameras"]):
        cam["img_dir"] = f"cam{i + 1}"
        cam["invalid_mask"] = MASK_FMT % (i + 1)
    doc["synthetic"] = meta
    return doc


def _write_config(out: Path, doc: dict[str, Any]) -> None:
    text = "# OmniMVS-layout dataset written by romni-synth (romnistereo.synth); see the 'synthetic' section.\n"
    text += yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=120)
    tmp = out / ".config.yaml.tmp"
    tmp.write_text(text)
    tmp.replace(out / CONFIG_FILE)


def _render_frames(rig: Rig, gt_width: int, supersample: int, preset: str, seed: int, min_depth: float,
                   frames: list[int], out: str) -> int:
    """Render and write the given frames (in this process or in a worker). Returns the count.

    Runs with one torch thread (see :func:`~romnistereo.synth.render.single_threaded`); use workers for parallelism.
    """
    renderer = RigRenderer(rig, gt_width, supersample)
    root = Path(out)
    gt_dir = root / (GT_DIR_FMT % gt_width)
    for frame in frames:
        result = renderer.render(make_scene(preset, seed, frame, min_depth))
        for i, img in enumerate(result.images):
            write_image(root / (IMG_FMT % (i + 1, frame)), img)
        write_invdepth(gt_dir / f"{frame:05d}.tiff", result.invdepth)
    return len(frames)


def _pool_context(start_method: str | None) -> multiprocessing.context.BaseContext:
    """``fork`` where available (no re-import of torch per worker, no ``__main__`` guard needed), else ``spawn``.

    Forking a process that has used torch's OpenMP pool is safe here because the workers run single-threaded
    (ATen then never enters an OpenMP region). Pass ``start_method="spawn"`` from heavily multi-threaded parents.
    """
    if start_method is None:
        start_method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    return multiprocessing.get_context(start_method)


def generate_dataset(
    preset: str,
    out: str | Path,
    frames: int,
    seed: int = 0,
    calib: str | Path = URBAN,
    scale: float = DEFAULT_SCALE,
    gt_width: int | None = None,
    overwrite: bool = False,
    workers: int = 1,
    supersample: int = 2,
    min_depth: float | None = None,
    start_method: str | None = None,
) -> GenerationResult:
    """Render a synthetic dataset folder in the OmniMVS layout (see the module docstring).

    Args:
        preset: ``omnithings``, ``omnihouse``, ``sunny``, ``cloudy`` or ``sunset``.
        out: output folder; must be absent, empty, or (with ``overwrite``) an earlier romni-synth output.
        frames: number of frames N (numbered 1..N).
        seed: non-negative seed; frame k depends only on (seed, preset family, k).
        calib: ``"urban"`` (the embedded real rig) or a path to an OmniMVS ``config.yaml``.
        scale: image scale applied to the calibration (0.25: 192x200 from the urban 768x800).
        gt_width: ground-truth panorama width W (W/2 rows, full sphere); default :func:`default_gt_width`.
        overwrite: replace an earlier romni-synth output in ``out``.
        workers: processes rendering in parallel (1: in this process); each renders with one torch thread.
        supersample: anti-aliasing subsamples per pixel edge (2: 4 rotated-grid samples).
        min_depth: override of the preset's minimum depth (m).
        start_method: multiprocessing start method of the workers (default: ``fork`` on Linux, else ``spawn``).

    Raises:
        OutputDirError: ``out`` holds foreign files, or an earlier output without ``overwrite``.
        ValueError: an argument out of range; ConfigError: an unreadable calibration.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    if frames < 1 or seed < 0 or workers < 1 or not scale > 0:
        raise ValueError(f"need frames >= 1, seed >= 0, workers >= 1, scale > 0; got {frames}, {seed}, {workers}, {scale}")
    out = Path(out)
    replace_old = _check_output_dir(out, overwrite)
    base = load_calibration(calib)
    rig = base if scale == 1 else base.scaled(scale)
    depth = PRESETS[preset].min_depth if min_depth is None else float(min_depth)
    reach = max(float(torch.linalg.vector_norm(c.cam2rig.translation)) for c in rig.cameras)
    if depth < reach + CAMERA_CLEARANCE:
        raise ValueError(f"minimum depth {depth} m must exceed the farthest camera ({reach:.3f} m from the rig "
                         f"centre) by {CAMERA_CLEARANCE} m; the geometry would come too close to the lenses")
    width = default_gt_width(scale) if gt_width is None else int(gt_width)
    if width < 4 or width % 4:
        raise ValueError(f"gt_width must be a positive multiple of 4, got {width}")

    start = time.perf_counter()
    if replace_old:
        _remove_old_output(out)
    out.mkdir(parents=True, exist_ok=True)
    meta: dict[str, Any] = {
        "generator": "romnistereo.synth",
        "generator_version": GENERATOR_VERSION,
        "preset": preset,
        "family": PRESETS[preset].family,
        "seed": int(seed),
        "frames": int(frames),
        "calib": str(calib),
        "scale": float(scale),
        "gt_width": width,
        "gt_phi_deg": 90.0,
        "supersample": int(supersample),
        "splits": split_frames(frames),
        "complete": False,
    }
    doc = _config_document(rig, depth, meta)
    _write_config(out, doc)  # first, so that an interrupted run is recognised as ours and can be --overwrite'n
    for i, cam in enumerate(rig.cameras):
        mask = np.where(cam.invalid_mask().numpy(), 255, 0).astype(np.uint8)
        write_image(out / (MASK_FMT % (i + 1)), mask)

    frame_ids = list(range(1, frames + 1))
    jobs = min(workers, frames)
    if jobs == 1:
        _render_frames(rig, width, supersample, preset, seed, depth, frame_ids, str(out))
    else:
        with ProcessPoolExecutor(max_workers=jobs, mp_context=_pool_context(start_method)) as pool:
            # Strided frame lists balance the load; each worker builds its renderer once.
            futures = [pool.submit(_render_frames, rig, width, supersample, preset, seed, depth,
                                   frame_ids[w::jobs], str(out)) for w in range(jobs)]
            for f in futures:
                f.result()
    meta["complete"] = True
    _write_config(out, doc)
    return GenerationResult(out, frames, time.perf_counter() - start)


class PresetRenderer:
    """What a synthetic DataModule renders a missing preset with (the data configs name it as its ``renderer``).

    Renders in this process (``workers=1``): the DataModule's caller may already hold threads or a GPU.
    """

    version: str = GENERATOR_VERSION

    def __call__(self, out: Path, *, preset: str, frames: int, seed: int, scale: float, gt_width: int) -> None:
        generate_dataset(preset=preset, out=out, frames=frames, seed=seed, scale=scale, gt_width=gt_width)

    def __repr__(self) -> str:
        return f"PresetRenderer(version={self.version!r})"
