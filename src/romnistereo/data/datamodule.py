"""LightningDataModules: the five real datasets, their combinations, and the synthetic presets.

A DataModule trains on the train split of one or more datasets (combined, each indexing its own frames),
validates on a held-out part of those train splits, and tests on the test split of every configured test set,
separately (``test/<name>/...`` metrics).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import lightning as L
import torch
from torch.utils.data import ConcatDataset, DataLoader, DistributedSampler, Sampler

from romnistereo.data.omnimvs import OmniMVSDataset, OmniMVSOptions
from romnistereo.data.splits import ValidationHoldout
from romnistereo.data.transforms import AugmentOptions
from romnistereo.geometry.sweep import default_cache_dir


def collate(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack tensors, keep ``frame``/``dataset`` as lists (a batch may mix datasets)."""
    out: dict[str, Any] = {}
    for key in samples[0]:
        values = [s[key] for s in samples]
        out[key] = torch.stack(values) if isinstance(values[0], torch.Tensor) else values
    return out


class StridedEvalSampler(Sampler[int]):
    """Rank ``r`` of ``n`` evaluates indices ``r, r+n, ...``: every frame exactly once over all ranks.

    Lightning's default DistributedSampler pads the last batch with repeated frames, which would count them twice
    in the test metrics; the metric states are summed across ranks instead (see OmniMVSMetrics). A rank may get
    one batch fewer than another, which is safe in ``trainer.test`` (Lightning does not wrap the model in DDP).
    """

    def __init__(self, length: int, rank: int, world_size: int) -> None:
        self.indices = list(range(rank, length, world_size))

    def __iter__(self):  # noqa: ANN204
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


def _distributed() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


class OmniMVSDataModule(L.LightningDataModule):
    """Datasets in the OmniMVS layout under one root (``<root>/<name>/config.yaml``).

    Args:
        root: folder holding the dataset folders.
        train_sets: names trained on together (e.g. ``[omnihouse, sunny]`` for fine-tuning).
        test_sets: names tested on, each separately.
        val_sets: names validated on (held-out train frames); default: the train sets.
        equirect_size: ``(H, W)`` of the output panorama; num_invdepth: N; phi_deg: latitude range.
        use_rgb: three input channels instead of grey.
        augment: photometric jitter and eraser on training frames.
        val_fraction / val_mode: the validation hold-out (see :class:`ValidationHoldout`).
        max_train_frames / max_val_frames / max_test_frames: cap each set's frames (a quick run), None = all.
        batch_size: frames per batch (the paper: 1).
        num_workers: loader processes; None = min(4, CPUs - 1) (0 on a one-core machine).
        pin_memory: None = when CUDA is available.
        cache_dir: where the sweep grids are cached (default :func:`default_cache_dir`).
        seed: augmentation seed.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        train_sets: Sequence[str] = ("omnithings",),
        test_sets: Sequence[str] = ("omnithings",),
        val_sets: Sequence[str] | None = None,
        equirect_size: Sequence[int] = (160, 640),
        num_invdepth: int = 192,
        phi_deg: float = 45.0,
        use_rgb: bool = False,
        augment: bool = True,
        val_fraction: float = 0.05,
        val_mode: str = "every",
        max_train_frames: int | None = None,
        max_val_frames: int | None = None,
        max_test_frames: int | None = None,
        batch_size: int = 1,
        num_workers: int | None = None,
        pin_memory: bool | None = None,
        cache_dir: str | os.PathLike | None = None,
        seed: int = 0,
    ) -> None:
        super().__init__()
        self.root = Path(root).expanduser()
        self.train_sets = [s.lower() for s in train_sets]
        self.test_sets = [s.lower() for s in test_sets]
        self.val_sets = [s.lower() for s in (val_sets if val_sets is not None else train_sets)]
        self.equirect_size = (int(equirect_size[0]), int(equirect_size[1]))
        self.num_invdepth = int(num_invdepth)
        self.phi_deg = float(phi_deg)
        self.use_rgb = use_rgb
        self.augment = augment
        self.holdout = ValidationHoldout(fraction=val_fraction, mode=val_mode)  # type: ignore[arg-type]
        self.max_frames = {"train": max_train_frames, "val": max_val_frames, "test": max_test_frames}
        self.batch_size = batch_size
        cpus = os.cpu_count() or 1
        self.num_workers = min(4, cpus - 1) if num_workers is None else num_workers
        self.pin_memory = torch.cuda.is_available() if pin_memory is None else pin_memory
        self.cache_dir = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
        self.seed = seed
        self._sets: dict[str, list[OmniMVSDataset]] = {}

    # -- names -------------------------------------------------------------------------------------------------

    @property
    def val_names(self) -> list[str]:
        return list(self.val_sets) if self.holdout.fraction > 0 else []

    @property
    def test_names(self) -> list[str]:
        return list(self.test_sets)

    def dataset_dir(self, name: str) -> Path:
        return self.root / name

    # -- datasets ----------------------------------------------------------------------------------------------

    def options(self, train: bool) -> OmniMVSOptions:
        return OmniMVSOptions(
            equirect_size=self.equirect_size,
            num_invdepth=self.num_invdepth,
            phi_deg=self.phi_deg,
            use_rgb=self.use_rgb,
            augment=self.augment and train,
            augmentation=AugmentOptions(),
            seed=self.seed,
            require_gt=True,
            holdout=self.holdout,
        )

    def make_dataset(self, name: str, split: str) -> OmniMVSDataset:
        ds = OmniMVSDataset(self.dataset_dir(name), split, self.options(split == "train"), name=name)
        cap = self.max_frames.get(split)
        if cap is not None and len(ds) > cap:
            ds = OmniMVSDataset(self.dataset_dir(name), list(ds.frames[:cap]), self.options(split == "train"),
                                name=name)
        return ds

    def setup(self, stage: str | None = None) -> None:
        # Build every split up front: missing files or bad configs fail here, before any training.
        wanted: dict[str, list[str]] = {}
        if stage in (None, "fit"):
            wanted["train"] = self.train_sets
            wanted["val"] = self.val_names
        if stage in (None, "fit", "test", "validate"):
            wanted["test"] = self.test_sets
            wanted.setdefault("val", self.val_names)
        for split, names in wanted.items():
            if split not in self._sets:
                self._sets[split] = [self.make_dataset(n, split) for n in names]

    def datasets(self, split: str) -> list[OmniMVSDataset]:
        if split not in self._sets:
            self.setup(None)
        return self._sets[split]

    def sweep_grids(self) -> dict[str, torch.Tensor]:
        """Sweep grids [4, H/2, W/2, N/2, 2] per dataset name (cached on disk, keyed by calibration)."""
        grids: dict[str, torch.Tensor] = {}
        names = dict.fromkeys(self.train_sets + self.val_names + self.test_sets)
        for name in names:
            ds = next((d for s in self._sets.values() for d in s if d.name == name), None)
            if ds is None:
                ds = OmniMVSDataset(self.dataset_dir(name), "all", self.options(False), name=name)
            grids[name] = ds.sweep_grids(self.cache_dir)
        return grids

    # -- loaders -----------------------------------------------------------------------------------------------

    def _loader(self, dataset: torch.utils.data.Dataset, kind: str) -> DataLoader:
        # The DataModule shards the data itself under DDP (the trainer configs set use_distributed_sampler: false).
        # Training: shuffled DistributedSampler. Validation runs inside fit, through the DDP-wrapped model, whose
        # forward broadcasts BatchNorm buffers: every rank needs the same batch count, so it is padded (a repeated
        # frame or two in the validation numbers). Test runs unwrapped: unpadded strides, every frame exactly once.
        rank, world = _distributed()
        sampler: Sampler[int] | None = None
        if world > 1:
            if kind == "test":
                sampler = StridedEvalSampler(len(dataset), rank, world)  # type: ignore[arg-type]
            else:
                sampler = DistributedSampler(dataset, world, rank, shuffle=kind == "train", seed=self.seed,
                                             drop_last=kind == "train")
        shuffle = kind == "train"
        return DataLoader(
            dataset,
            batch_size=self.batch_size,
            shuffle=shuffle and sampler is None,
            sampler=sampler,
            num_workers=self.num_workers,
            pin_memory=self.pin_memory,
            persistent_workers=self.num_workers > 0,
            collate_fn=collate,
            drop_last=shuffle and len(dataset) >= self.batch_size,  # type: ignore[arg-type]
        )

    def train_dataloader(self) -> DataLoader:
        sets = self.datasets("train")
        return self._loader(sets[0] if len(sets) == 1 else ConcatDataset(sets), "train")

    def val_dataloader(self) -> list[DataLoader]:
        return [self._loader(ds, "val") for ds in self.datasets("val")]

    def test_dataloader(self) -> list[DataLoader]:
        return [self._loader(ds, "test") for ds in self.datasets("test")]

    def state_dict(self) -> dict[str, Any]:
        return {"root": str(self.root), "train_sets": self.train_sets, "test_sets": self.test_sets}


class SyntheticRenderer(Protocol):
    """Renders one synthetic preset into a new dataset folder (:class:`romnistereo.synth.PresetRenderer`).

    The data layer only calls it: the data configs name the renderer, so that data never imports synth.
    """

    #: The generator's version: part of the cache key, so that a changed generator renders afresh.
    version: str

    def __call__(self, out: Path, *, preset: str, frames: int, seed: int, scale: float, gt_width: int) -> None: ...


class SyntheticDataModule(OmniMVSDataModule):
    """The embedded default: synthetic datasets rendered by ``romni-synth``, generated on first use.

    Each preset is rendered once into ``<cache_dir>/synthetic/<preset>-<digest>/`` (the digest covers every
    generator argument and the renderer's version) and reused afterwards; generation writes into a temporary
    folder renamed into place, so concurrent runs never see a half-written dataset.

    Args:
        renderer: renders a missing preset (``romnistereo.synth.PresetRenderer()``; the data configs pass it).
        frames: frames rendered per preset (the generator's own train/test split applies).
        scale: image scale of the urban rig (0.25 -> 192x200 fisheyes).
        gt_width: GT panorama width (default: the panorama width ``equirect_size[1]``).
        synth_seed: scene seed.
        Other arguments as :class:`OmniMVSDataModule` (``root`` is the cache).
    """

    def __init__(
        self,
        train_sets: Sequence[str] = ("omnithings",),
        test_sets: Sequence[str] = ("omnithings",),
        frames: int = 64,
        scale: float = 0.25,
        gt_width: int | None = None,
        synth_seed: int = 0,
        cache_dir: str | os.PathLike | None = None,
        *,
        renderer: SyntheticRenderer,
        **kwargs: Any,
    ) -> None:
        cache = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
        super().__init__(root=cache / "synthetic", train_sets=train_sets, test_sets=test_sets, cache_dir=cache,
                         **kwargs)
        self.frames = int(frames)
        self.scale = float(scale)
        self.gt_width = int(gt_width) if gt_width is not None else self.equirect_size[1]
        self.synth_seed = int(synth_seed)
        self.renderer = renderer

    def _generator_args(self, preset: str) -> dict[str, Any]:
        return {"preset": preset, "frames": self.frames, "seed": self.synth_seed, "scale": self.scale,
                "gt_width": self.gt_width}

    def dataset_dir(self, name: str) -> Path:
        args = self._generator_args(name) | {"version": self.renderer.version}
        digest = hashlib.sha256(json.dumps(args, sort_keys=True).encode()).hexdigest()[:12]
        return self.root / f"{name}-{digest}"

    def prepare_data(self) -> None:
        """Render every missing preset (Lightning calls this on one process only)."""
        for name in dict.fromkeys(self.train_sets + self.val_sets + self.test_sets):
            target = self.dataset_dir(name)
            if (target / "config.yaml").is_file():
                continue
            self.root.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(dir=self.root, prefix=f".{target.name}."))
            try:
                self.renderer(tmp / "data", **self._generator_args(name))
                try:
                    os.rename(tmp / "data", target)
                except OSError:
                    if not (target / "config.yaml").is_file():  # another process won the race otherwise
                        raise
            finally:
                shutil.rmtree(tmp, ignore_errors=True)

    def setup(self, stage: str | None = None) -> None:
        self.prepare_data()  # idempotent; covers direct use without a Trainer
        super().setup(stage)
