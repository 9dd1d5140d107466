"""Shared fixtures: a tiny OmniMVS-layout dataset written by hand, isolated cache and run folders."""

from __future__ import annotations

import importlib.util
import math
from collections.abc import Callable
from functools import partial
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import yaml
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from romnistereo.apps.common import register_resolvers
from romnistereo.formats import write_image, write_invdepth
from romnistereo.geometry import OcamCamera, Rig
from romnistereo.model import AllWeighting, Interleaving, OppositeAdaptive

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "omnimvs_samples"
CONF = Path(__file__).resolve().parents[1] / "conf"

#: The tiny rig: 24x32 fisheyes (equidistant lens, 220 deg), panorama 8x32 (GT over the full sphere: 16x32), N=16.
TINY_IMG = (24, 32)
TINY_EQUI = (8, 32)
TINY_N = 16
TINY_MIN_DEPTH = 0.5


# Factories as Hydra's _partial_ builds them: the model calls them with channels=C.
GENERATORS = {
    "interleaving": partial(Interleaving),
    "opposite_adaptive_ge": partial(OppositeAdaptive, grid_embedding=True),
    "opposite_adaptive": partial(OppositeAdaptive, grid_embedding=False),
    "all_weighting_ge": partial(AllWeighting, grid_embedding=True),
    "all_weighting": partial(AllWeighting, grid_embedding=False),
}


#: Each ablation row's (volume generator config, context class) as romni-train saves them in config.yaml, written
#: out by hand from conf/variant and conf/model.
VARIANT_MODELS = {
    "interleaving": ({"_target_": "romnistereo.model.Interleaving", "_partial_": True}, "AdaptiveContext"),
    "all_weighting": ({"_target_": "romnistereo.model.AllWeighting", "_partial_": True, "grid_embedding": False},
                      "AdaptiveContext"),
    "no_grid_embedding": ({"_target_": "romnistereo.model.OppositeAdaptive", "_partial_": True,
                           "grid_embedding": False}, "AdaptiveContext"),
    "zero_context": ({"_target_": "romnistereo.model.OppositeAdaptive", "_partial_": True, "grid_embedding": True},
                     "ZeroContext"),
    "full": ({"_target_": "romnistereo.model.OppositeAdaptive", "_partial_": True, "grid_embedding": True},
             "AdaptiveContext"),
}


def tiny_camera(cam_id: int, pose: list[float], img_size: tuple[int, int] = TINY_IMG, f: float | None = None) -> OcamCamera:
    """Equidistant lens ``rho = f * angle-from-axis`` (f = height/4 by default: the 220 deg FoV fills the image).

    Only ``inv_poly`` is equidistant; ``poly`` is a pinhole stand-in, so exact (refined) projections beyond 90 deg
    differ from the sweep's. Tests that need both directions consistent use their own lens.
    """
    h, w = img_size
    f = h / 4.0 if f is None else f
    return OcamCamera(cam_id=cam_id, poly=(-f, 0.0, 0.0), inv_poly=(f * math.pi / 2, f),
                      center=((h - 1) / 2, (w - 1) / 2), affine=(1.0, 0.0, 0.0), image_size=img_size,
                      max_fov_deg=220.0, pose=tuple(float(x) for x in pose), img_dir=f"cam{cam_id}")


def tiny_rig(img_size: tuple[int, int] = TINY_IMG, min_depth: float = TINY_MIN_DEPTH) -> Rig:
    """Four tiny cameras 0.5 m from the centre, looking front, right, back, left."""
    poses = [[0, 0, 0, 0, 0, 0.5], [0, math.pi / 2, 0, 0.5, 0, 0], [0, math.pi, 0, 0, 0, -0.5],
             [0, -math.pi / 2, 0, -0.5, 0, 0]]
    cams = tuple(tiny_camera(i + 1, p, img_size) for i, p in enumerate(poses))
    return Rig(cams, min_depth, {"img_fmt": "cam%d/%05d.png"})


def write_tiny_dataset(root: Path, frames: int = 6, test: int = 2, seed: int = 0) -> Path:
    """An OmniMVS-layout folder with random RGB images and GT; ``synthetic.splits`` = last ``test`` frames test."""
    rng = np.random.default_rng(seed)
    doc = tiny_rig().to_config()
    doc["dataset"].update({"start": 1, "step": 1, "end": frames})
    doc["synthetic"] = {"splits": {"train": [[1, frames - test]], "test": [[frames - test + 1, frames]]}}
    root.mkdir(parents=True, exist_ok=True)
    (root / "config.yaml").write_text(yaml.safe_dump(doc))
    for f in range(1, frames + 1):
        for cam in range(1, 5):
            write_image(root / f"cam{cam}" / f"{f:05d}.png", rng.integers(0, 256, (*TINY_IMG, 3), dtype=np.uint8))
        inv = rng.uniform(0.05, 1.0 / TINY_MIN_DEPTH, (TINY_EQUI[1] // 2, TINY_EQUI[1])).astype(np.float32)
        write_invdepth(root / f"omnidepth_gt_{TINY_EQUI[1]}" / f"{f:05d}.tiff", inv)
    return root


def compose_tiny_train(data_root: Path, run_dir: Path, *extra: str) -> DictConfig:
    """The train config on the tiny dataset under ``data_root`` (named ``tiny``), writing into ``run_dir``."""
    register_resolvers()
    overrides = [
        "data=omnithings", f"paths.data_root={data_root}", "data.train_sets=[tiny]", "data.test_sets=[tiny]",
        f"data.equirect_size=[{TINY_EQUI[0]},{TINY_EQUI[1]}]", f"data.num_invdepth={TINY_N}", "data.num_workers=0",
        "data.augment=false", "data.val_fraction=0.25", "data.max_val_frames=null", "model.iters=2",
        "trainer.max_epochs=2", "logger=csv", "callbacks=minimal", "callbacks.last_checkpoint.every_n_train_steps=2",
        "trainer.enable_model_summary=false", f"paths.run_dir={run_dir}", *extra,
    ]
    with initialize_config_dir(str(CONF), version_base="1.3"):
        return compose("train", overrides=overrides)


def load_benchmark(name: str) -> ModuleType:
    """The script ``benchmarks/<name>.py`` as a module (the benchmarks are scripts, not an installed package)."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def tiny_dataset(tmp_path: Path) -> Callable[..., Path]:
    """Factory: ``tiny_dataset(name="tiny", frames=6, test=2)`` -> the dataset folder under ``tmp_path/data``."""

    def make(name: str = "tiny", frames: int = 6, test: int = 2, seed: int = 0) -> Path:
        return write_tiny_dataset(tmp_path / "data" / name, frames, test, seed)

    return make


@pytest.fixture(autouse=True)
def isolated_dirs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Keep caches, runs and wandb files of every test inside its tmp folder."""
    monkeypatch.setenv("ROMNI_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("ROMNI_RUNS_DIR", str(tmp_path / "runs"))
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
