"""What ``romni-bench`` measures: the sizes, the case names, and the fixtures (rig, sweep grids, input images,
weights) that every worker builds the same way, so that both networks see the same inputs."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

#: The cases that time something other than the network; each runs once, whatever the backends.
AUX_CASES = ("sweep_grid", "dataloader", "synth_render")
DEFAULT_CASES = (
    "infer_C4,infer_C8,infer_C32,infer_C64,infer_C4_bf16,infer_C32_bf16,train_step_C4,train_step_C4_keepall,"
    "train_step_C4_lowmem,"
    "sweep_grid,dataloader,synth_render"
)
#: Training memory modes of a case name's suffix and the ``recompute`` level each one sets: none (the model's
#: default level), ``_light``, ``_cheap``, ``_keepall`` (keep every activation) and ``_lowmem`` (recompute all).
MEMORY_MODES: dict[str, str | None] = {"default": None, "light": "light", "cheap": "cheap", "keepall": "none",
                                       "lowmem": "all"}
PRECISIONS = ("fp32", "bf16")
CASE_FORMS = ("infer_C<c>[_bf16], train_step_C<c>[_bf16][_light|_cheap|_keepall|_lowmem], "
              + ", ".join(AUX_CASES))
SHARED_SUNNY = Path(__file__).resolve().parents[4] / "shared" / "omnimvs_samples" / "sunny_single"

_NETWORK_CASE = re.compile(r"(infer|train_step)_C(\d+)((?:_[A-Za-z0-9]+)*)")


class UnknownCaseError(ValueError):
    """A case name that is neither a network case nor one of :data:`AUX_CASES`."""


class NetworkCase(NamedTuple):
    """A network case's name, parsed: ``infer_C32_bf16`` -> ('infer', 32, 'bf16', 'default')."""

    kind: str  # "infer" or "train"
    base_channel: int
    precision: str  # one of PRECISIONS
    memory: str  # a key of MEMORY_MODES


@dataclass(frozen=True)
class Size:
    """One benchmark size: fisheye images -> panorama, N inverse depths, and the rig used for the grids."""

    name: str
    image_size: tuple[int, int]
    equirect_size: tuple[int, int]
    num_invdepth: int
    rig_scale: float  # of the urban rig (768x800)


SIZES = {
    "paper": Size("paper", (768, 800), (160, 640), 192, 1.0),
    "synthetic": Size("synthetic", (192, 200), (64, 256), 64, 0.25),
}


def parse_case(case: str) -> NetworkCase:
    """The parts of a network case's name; :class:`UnknownCaseError` for anything else (the aux cases too)."""
    match = _NETWORK_CASE.fullmatch(case)
    if match is None:
        raise UnknownCaseError(f"unknown case {case!r}: the cases are {CASE_FORMS}")
    tokens = [t for t in match.group(3).split("_") if t]
    precision = [t for t in tokens if t in PRECISIONS]
    memory = [t for t in tokens if t in MEMORY_MODES]
    unknown = [t for t in tokens if t not in PRECISIONS and t not in MEMORY_MODES]
    if unknown or len(precision) > 1 or len(memory) > 1:
        raise UnknownCaseError(f"unknown case {case!r}: the cases are {CASE_FORMS}")
    kind = "train" if match.group(1) == "train_step" else "infer"
    return NetworkCase(kind, int(match.group(2)), precision[0] if precision else "fp32",
                       memory[0] if memory else "default")


def check_case(case: str) -> None:
    """Raise :class:`UnknownCaseError` unless ``case`` is a network case or one of :data:`AUX_CASES`."""
    if case not in AUX_CASES:
        parse_case(case)


def load_size_rig(size: Size, rig_config: str | None = None) -> Any:
    """The rig of a size: ``rig_config`` if given, else the Sunny calibration (../shared) or the embedded urban rig,
    scaled to the size's images."""
    from romnistereo.geometry.rig import load_rig

    if rig_config:
        rig = load_rig(rig_config)
    elif (SHARED_SUNNY / "config.yaml").is_file():
        rig = load_rig(SHARED_SUNNY / "config.yaml")
    else:
        from romnistereo.synth import load_calibration

        rig = load_calibration("urban")
    if tuple(rig.image_size) != tuple(size.image_size):
        rig = rig.scaled(size.image_size[0] / rig.image_size[0])
    return rig


def size_grids(size: Size, cache_dir: str, rig_config: str | None = None) -> Any:
    """[4, h, w, n, 2] sweep grids of the size's rig (cached in ``cache_dir``)."""
    from romnistereo.geometry.sweep import SweepSpec, load_or_build_sweep_grids

    spec = SweepSpec(size.equirect_size, size.num_invdepth)
    return load_or_build_sweep_grids(load_size_rig(size, rig_config), spec, cache_dir=cache_dir)


def size_images(size: Size, seed: int = 0) -> Any:
    """[1, 4, 1, H, W] inputs: the real Sunny frame (normalised as the data pipeline does) at the paper size when
    ../shared is there, else a fixed random image."""
    import numpy as np
    import torch

    if size.name == "paper" and (SHARED_SUNNY / "config.yaml").is_file():
        try:
            from romnistereo.data.omnimvs import OmniMVSDataset, OmniMVSOptions

            ds = OmniMVSDataset(SHARED_SUNNY, [1], OmniMVSOptions(size.equirect_size, size.num_invdepth))
            return ds[0]["images"][None].float()
        except Exception:  # noqa: BLE001 - fall back to random inputs
            pass
    g = np.random.default_rng(seed)
    return torch.from_numpy(g.standard_normal((1, 4, 1, *size.image_size)).astype(np.float32))


def write_weights(path: str, base_channel: int, num_invdepth: int, weights: str | None, seed: int) -> None:
    """An official-format checkpoint to load into both networks: ``weights`` (official .pth, or ours) re-saved, or
    a seeded random initialisation with non-trivial BatchNorm statistics."""
    import torch

    from romnistereo.model import RomniStereo, build_model_from_checkpoint, save_official_checkpoint

    if weights:
        model = build_model_from_checkpoint(weights, num_invdepth=num_invdepth)
        if model.base_channel != base_channel:
            raise SystemExit(f"--weights {weights} has base_channel {model.base_channel}, "
                             f"the case needs {base_channel}")
    else:
        torch.manual_seed(seed)
        model = RomniStereo(base_channel=base_channel, num_invdepth=num_invdepth)
        g = torch.Generator().manual_seed(seed + 1)
        with torch.no_grad():
            for m in model.modules():
                if isinstance(m, torch.nn.BatchNorm2d):
                    m.running_mean.copy_(torch.rand(m.running_mean.shape, generator=g) - 0.5)
                    m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) + 0.5)
            # Untrained residual steps would leave the estimate clamped at 0 (a constant output that hides any
            # difference): a bias that walks it to mid-range in 12 iterations makes the output depend on the data.
            model.update_block.depth_head.conv2.bias.fill_(num_invdepth / 2 / 2 / 12)
    save_official_checkpoint(model, path)


def parse_weights(values: list[str] | None) -> dict[int, str]:
    """``--weights`` values (``PATH`` or ``C=PATH``) by base channel count."""
    out: dict[int, str] = {}
    for v in values or []:
        if "=" in v:
            c, path = v.split("=", 1)
            out[int(c.lstrip("Cc"))] = path
        else:
            from romnistereo.model import read_official_checkpoint

            _, opts = read_official_checkpoint(v)
            out[int(opts["base_channel"])] = v
    return out
