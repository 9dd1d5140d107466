"""The official RomniStereo code (a checkout of HalleyJiang/RomniStereo), imported at run time: its network, its
checkpoint loader and its sweep-grid builder. Nothing of it is copied into this project."""

from __future__ import annotations

import importlib
import sys
import types
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

#: The official top-level packages (their names clash with nothing of ours, but may with another checkout's).
TOP_LEVEL = ("module", "utils")
#: What the official dataset.py and utils/image.py import at their top that the grid builder never uses.
UNUSED_BY_THE_GRID_BUILDER = ("torchvision", "torchvision.transforms", "open3d", "tifffile", "skimage", "skimage.io",
                              "skimage.transform")


def import_official(repo: str) -> types.ModuleType:
    """``module.network`` of an official checkout (put first on ``sys.path``; earlier ``module`` / ``utils``
    imports are dropped so that this checkout's are the ones found)."""
    repo = str(Path(repo).expanduser().resolve())
    if not (Path(repo) / "module" / "network.py").is_file():
        raise SystemExit(f"--reference-repo {repo}: no module/network.py (a checkout of HalleyJiang/RomniStereo?)")
    for name in list(sys.modules):
        if name.split(".")[0] in TOP_LEVEL:
            del sys.modules[name]
    sys.path.insert(0, repo)
    warnings.filterwarnings("ignore", category=FutureWarning)
    try:
        return importlib.import_module("module.network")
    except ImportError as err:
        raise SystemExit(f"the official network does not import ({err}); pip install -e '.[bench]'") from err


def official_module(name: str) -> types.ModuleType:
    """An already imported official module, e.g. ``module.corr`` (after :func:`import_official`)."""
    if name not in sys.modules:
        raise RuntimeError(f"{name} is not imported: call import_official first")
    return sys.modules[name]


def load_official(network: types.ModuleType, path: str) -> Any:
    """``network.ROmniStereo`` with an official-format checkpoint's options and weights."""
    import torch

    snapshot = torch.load(path, map_location="cpu", weights_only=False)
    opts = dict(snapshot["net_opts"])
    try:
        from easydict import EasyDict

        opts = EasyDict(opts)
    except ImportError:
        pass
    net = network.ROmniStereo(opts)
    state = {k[len("module."):] if k.startswith("module.") else k: v for k, v in snapshot["net_state_dict"].items()}
    net.load_state_dict(state, strict=True)
    return net


def stub_missing(names: tuple[str, ...]) -> None:
    """Stand in empty modules for those of ``names`` that are not installed (this process only)."""
    for name in names:
        try:
            importlib.import_module(name)
        except ImportError:
            stub = types.ModuleType(name)
            stub.__getattr__ = lambda attr, _n=name: None  # type: ignore[attr-defined]
            sys.modules[name] = stub
            parent, _, child = name.rpartition(".")
            if parent in sys.modules:
                setattr(sys.modules[parent], child, stub)


def official_grid_builder(repo: str, rig: Any, equirect_size: tuple[int, int], num_invdepth: int
                          ) -> Callable[[], list[Any]]:
    """The official Dataset's own sweep set-up and grid builder for ``rig``, as a function that builds the four
    grids ([h, w, n, 2] arrays). It runs on an object with just the attributes they read: the Dataset constructor
    itself wants a whole dataset folder."""
    import_official(repo)
    stub_missing(UNUSED_BY_THE_GRID_BUILDER)
    dataset = importlib.import_module("dataset")
    ocam_mod = importlib.import_module("utils.ocam")
    common = importlib.import_module("utils.common")
    ocams = []
    for cam_cfg in rig.to_config()["cameras"]:
        ocam = ocam_mod.OcamModel()
        ocam.setConfig(cam_cfg)
        ocams.append(ocam)
    holder = types.SimpleNamespace(equirect_size=list(equirect_size), phi_deg=45.0, phi2_deg=-1.0,
                                   min_depth=rig.min_depth, max_depth=1.0 / common.EPS, num_invdepth=num_invdepth,
                                   num_downsample=1, ocams=ocams)
    dataset.Dataset._Dataset__initSweep(holder, load_lut=False)
    return lambda: dataset.Dataset.buildLookupTable(holder)
