"""A finished ``romni-train`` run rebuilt from its folder: the Lightning module of one of its checkpoints and the
data module of its saved config, for the analysis scripts under ``benchmarks/``."""

from __future__ import annotations

from pathlib import Path

from hydra.utils import instantiate
from lightning.pytorch import LightningDataModule
from omegaconf import OmegaConf

from romnistereo.apps.common import register_resolvers
from romnistereo.training.lineage import RUN_CONFIG
from romnistereo.training.module import RomniStereoModule


def load_run(run_dir: Path, checkpoint: str = "last", cache_dir: str | None = None,
             stage: str = "fit") -> tuple[RomniStereoModule, LightningDataModule]:
    """(module on the CPU with the run's sweep grids registered, data module set up for ``stage``) of the run in
    ``run_dir`` at ``checkpoints/<checkpoint>.ckpt``; ``cache_dir`` replaces the run's ``paths.cache_dir`` (where
    its synthetic data is). A missing checkpoint stops with a message naming it, before any data is read."""
    path = run_dir / "checkpoints" / f"{checkpoint}.ckpt"
    if not path.is_file():
        raise SystemExit(f"{path}: no such checkpoint (--checkpoint names a file of {path.parent} without .ckpt)")
    register_resolvers()
    cfg = OmegaConf.load(run_dir / RUN_CONFIG)
    if cache_dir is not None:
        cfg.paths.cache_dir = cache_dir
    datamodule = instantiate(cfg.data)
    datamodule.setup(stage)
    module = RomniStereoModule.load_from_checkpoint(path, map_location="cpu")
    module.set_sweep_grids(datamodule.sweep_grids())
    return module, datamodule
