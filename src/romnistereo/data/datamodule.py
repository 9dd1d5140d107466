"""LightningDataModules: the five real datasets, their combinations, and the synthetic presets.

A DataModule trains on the train split of one or more datasets (combined, each indexing its own frames) and tests
on the test split of every configured test set, separately (``test/<name>/...`` metrics). Validation never uses
test frames; its source (:attr:`OmniMVSDataModule.val_source`) is either

* ``"train_subset"`` (``val_fraction: 0``, the real datasets' default): ``max_val_frames`` evenly spaced frames
  of each train split, which stay in training, validated without augmentation and logged as
  ``val/<name>_train/...``: a fit check on frames the model trains on, which takes no frames from the recipe; or
* ``"held_out"`` (``val_fraction > 0``): those frames are removed from training (:class:`ValidationHoldout`),
  logged as ``val/<name>/...``; or ``"none"`` (``max_val_frames: 0``).

The training loader is :class:`~romnistereo.data.loading.ResumableDataLoader` over an
:class:`~romnistereo.data.loading.EpochSampler`: augmentation drawn per (seed, epoch, frame), exact mid-epoch resume.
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
from torch.utils.data import DataLoader, DistributedSampler, Sampler

from romnistereo.data.loading import EpochSampler, FrameConcat, ResumableDataLoader, default_num_workers
from romnistereo.data.omnimvs import OmniMVSDataset, OmniMVSOptions, check_dataset_root
from romnistereo.data.splits import REAL_SPLITS, ValidationHoldout
from romnistereo.data.transforms import AugmentOptions
from romnistereo.geometry.sweep import default_cache_dir


#: The datasets the paper trains on (OmniThings to pre-train, OmniHouse + Sunny to fine-tune); Cloudy and Sunset
#: are test sets only.
PAPER_TRAIN_SETS = ("omnithings", "omnihouse", "sunny")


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
        val_sets: names validated on (train frames, see the module docstring); default: the train sets.
        equirect_size: ``(H, W)`` of the output panorama; num_invdepth: N; phi_deg: latitude range.
        use_rgb: three input channels instead of grey.
        augment: photometric jitter and eraser on training frames.
        val_fraction / val_mode: 0 validates on a subset of the training frames; > 0 holds that share of the train
            split out of training for validation (see :class:`ValidationHoldout`).
        max_train_frames / max_test_frames: cap each set's frames (a quick run), None = all.
        max_val_frames: validation frames per set: the evenly spaced training frames of ``val_fraction: 0``, or
            the first held-out ones; None = all, 0 = no validation.
        shared_grids: None sweeps each frame with its own dataset's grids; ``"first"`` sweeps every training frame
            with the first train set's grids, as the official ``MultiDataset`` does (validation and test frames keep
            their own).
        batch_size: frames per batch (the paper: 1).
        num_workers: loader processes; None = :func:`~romnistereo.data.loading.default_num_workers` (the CPUs
            this process may use, minus one, at most 4).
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
        val_fraction: float = 0.0,
        val_mode: str = "every",
        max_train_frames: int | None = None,
        max_val_frames: int | None = None,
        max_test_frames: int | None = None,
        shared_grids: str | None = None,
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
        try:
            self.holdout = ValidationHoldout(fraction=val_fraction, mode=val_mode)  # type: ignore[arg-type]
        except ValueError as err:
            raise ValueError(f"data.val_fraction / data.val_mode: {err}") from err
        self.max_frames = {"train": max_train_frames, "val": max_val_frames, "test": max_test_frames}
        if shared_grids not in (None, "first"):
            raise ValueError(f"data.shared_grids must be null (each dataset's own grids) or 'first', got {shared_grids!r}")
        self.shared_grids = shared_grids
        self.batch_size = batch_size
        self.num_workers = default_num_workers() if num_workers is None else num_workers
        self.pin_memory = torch.cuda.is_available() if pin_memory is None else pin_memory
        self.cache_dir = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
        self.seed = seed
        self._sets: dict[str, list[OmniMVSDataset]] = {}
        #: The training loader last made (whose position a checkpoint saves) and a checkpoint's position that the
        #: next training loader starts from (see ``load_state_dict``).
        self._train_loader: ResumableDataLoader | None = None
        self._resume_point: dict[str, Any] | None = None

    # -- names -------------------------------------------------------------------------------------------------

    @property
    def val_source(self) -> str:
        """``"train_subset"``, ``"held_out"`` or ``"none"`` (see the module docstring)."""
        if self.max_frames["val"] == 0:
            return "none"
        return "held_out" if self.holdout.fraction > 0 else "train_subset"

    @property
    def val_names(self) -> list[str]:
        """The validation sets' labels, one per validation loader: ``<name>_train`` for a subset of the training
        frames, ``<name>`` for held-out frames (the ``val/<label>/...`` metric names)."""
        if self.val_source == "none":
            return []
        suffix = "_train" if self.val_source == "train_subset" else ""
        return [f"{name}{suffix}" for name in self.val_sets]

    def val_description(self) -> str:
        """One line for the logs: what the validation numbers are measured on."""
        if self.val_source == "none":
            return "no validation (data.max_val_frames=0)"
        counts = ", ".join(f"{ds.name} {len(ds)}" for ds in self.datasets("val"))
        if self.val_source == "train_subset":
            return (f"validation on training frames (evenly spaced, unaugmented; still trained on): {counts} "
                    "frames; data.val_fraction > 0 holds frames out instead")
        return f"validation on frames held out of training (data.val_fraction={self.holdout.fraction}): {counts} frames"

    def recipe_deviations(self) -> list[str]:
        """Where this data differs from the paper's data recipe, by name, for the run's recipe record.

        The contract: a sorted list drawn from

        * ``"data"``: the train frames are not the whole official train split(s) of the paper's training datasets
          (:data:`PAPER_TRAIN_SETS`; another dataset, synthetic data, ``max_train_frames``, a dataset folder with
          its own split), or the samples
          differ from the paper's (no augmentation, RGB input, panorama other than 160 x 640 at +-45 deg,
          N != 192, batch size != 1);
        * ``"validation frames"``: frames were held out of training (``val_fraction > 0``);
        * ``"grids"``: several train sets each swept with their own grids, where the official training sweeps all
          with the first set's (``shared_grids: first``).

        An empty list: the data follows the paper. Which of the paper's sets a stage trains on (OmniThings, or
        OmniHouse + Sunny) is the experiment's business, not checked here.
        """
        out: set[str] = set()
        official = all(name in PAPER_TRAIN_SETS for name in self.train_sets) and self.max_frames["train"] is None
        for ds in self._sets.get("train", []):  # built: their frames must be the official split
            official &= ds.name in REAL_SPLITS and set(REAL_SPLITS[ds.name].train) == set(ds.frames)
        if self.holdout.fraction > 0:
            out.add("validation frames")
        samples = (self.augment and not self.use_rgb and self.equirect_size == (160, 640) and self.phi_deg == 45.0
                   and self.num_invdepth == 192 and self.batch_size == 1)
        if not (official and samples and self._official_data()):
            out.add("data")
        if len(self.train_sets) > 1 and self.shared_grids != "first":
            out.add("grids")
        return sorted(out)

    def _official_data(self) -> bool:
        """Whether the datasets are the released ones (a subclass of generated data says no)."""
        return True

    @property
    def test_names(self) -> list[str]:
        return list(self.test_sets)

    def dataset_dir(self, name: str) -> Path:
        return self.root / name

    def check_sources(self) -> None:
        """Fail on a missing dataset folder or ``config.yaml`` before anything is built (a ``DataFileError`` that
        names it)."""
        for name in dict.fromkeys(self.train_sets + self.val_sets + self.test_sets):
            check_dataset_root(self.dataset_dir(name))

    # -- datasets ----------------------------------------------------------------------------------------------

    def options(self, train: bool, grids_name: str | None = None) -> OmniMVSOptions:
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
            grids_name=grids_name,
        )

    def make_dataset(self, name: str, split: str) -> OmniMVSDataset:
        """The frames of ``name`` for ``split`` (``train``, ``val`` or ``test``), capped by ``max_<split>_frames``."""
        train = split == "train"
        grids = self.train_sets[0] if train and self.shared_grids == "first" else None
        options = self.options(train, grids)
        cap = self.max_frames.get(split)
        if split == "val" and self.val_source == "train_subset":
            frames = self.make_dataset(name, "train").frames
            n = len(frames)
            k = n if cap is None else min(cap, n)
            # Evenly spaced, each the middle of its n/k block: spread over the whole split, no RNG.
            picked = [frames[(2 * i + 1) * n // (2 * k)] for i in range(k)]
            return OmniMVSDataset(self.dataset_dir(name), picked, options, name=name)
        ds = OmniMVSDataset(self.dataset_dir(name), split, options, name=name)
        if cap is not None and len(ds) > cap:
            ds = OmniMVSDataset(self.dataset_dir(name), list(ds.frames[:cap]), options, name=name)
        return ds

    def setup(self, stage: str | None = None) -> None:
        # Build every split up front: missing files or bad configs fail here, before any training.
        wanted: dict[str, list[str]] = {}
        if stage in (None, "fit"):
            wanted["train"] = self.train_sets
            wanted["val"] = self.val_sets if self.val_source != "none" else []
        if stage in (None, "fit", "test", "validate"):
            wanted["test"] = self.test_sets
            wanted.setdefault("val", self.val_sets if self.val_source != "none" else [])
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
        names = dict.fromkeys(self.train_sets + self.val_sets + self.test_sets)
        for name in names:
            ds = next((d for s in self._sets.values() for d in s if d.name == name), None)
            if ds is None:
                ds = OmniMVSDataset(self.dataset_dir(name), "all", self.options(False), name=name)
            grids[name] = ds.sweep_grids(self.cache_dir)
        return grids

    # -- loaders -----------------------------------------------------------------------------------------------

    def _loader(self, dataset: torch.utils.data.Dataset, kind: str) -> DataLoader:
        # The DataModule shards the data itself under DDP (the trainer configs set use_distributed_sampler: false).
        # Training: EpochSampler, sharded and resumable (see romnistereo.data.loading). Validation runs inside fit,
        # through the DDP-wrapped model, whose
        # forward broadcasts BatchNorm buffers: every rank needs the same batch count, so it is padded (a repeated
        # frame or two in the validation numbers). Test runs unwrapped: unpadded strides, every frame exactly once.
        rank, world = _distributed()
        if kind == "train":
            sampler = EpochSampler(len(dataset), seed=self.seed, shuffle=True, rank=rank,  # type: ignore[arg-type]
                                   world_size=world)
            loader = ResumableDataLoader(
                dataset, batch_size=self.batch_size, sampler=sampler, num_workers=self.num_workers,
                pin_memory=self.pin_memory, persistent_workers=self.num_workers > 0, collate_fn=collate,
                drop_last=len(sampler) >= self.batch_size,
            )
            if self._resume_point is not None:
                loader.load_state_dict(self._resume_point)
                self._resume_point = None
            self._train_loader = loader
            return loader
        sampler: Sampler[int] | None = None
        if world > 1:
            if kind == "test":
                sampler = StridedEvalSampler(len(dataset), rank, world)  # type: ignore[arg-type]
            else:
                sampler = DistributedSampler(dataset, world, rank, shuffle=False)
        return DataLoader(
            dataset,
            batch_size=self.batch_size,
            shuffle=False,
            sampler=sampler,
            num_workers=self.num_workers,
            pin_memory=self.pin_memory,
            persistent_workers=self.num_workers > 0,
            collate_fn=collate,
        )

    def train_dataloader(self) -> ResumableDataLoader:
        sets = self.datasets("train")
        return self._loader(sets[0] if len(sets) == 1 else FrameConcat(sets), "train")  # type: ignore[return-value]

    def val_dataloader(self) -> list[DataLoader]:
        return [self._loader(ds, "val") for ds in self.datasets("val")]

    def test_dataloader(self) -> list[DataLoader]:
        return [self._loader(ds, "test") for ds in self.datasets("test")]

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint keeps of the data: the datasets and the training loader's resume point."""
        state: dict[str, Any] = {"root": str(self.root), "train_sets": self.train_sets, "test_sets": self.test_sets}
        if self._train_loader is not None:
            state["train_loader"] = self._train_loader.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Take a checkpoint's resume point for the next training loader.

        Lightning restores the DataModule before anything asks for a loader, but it builds the fit loop's training
        loader early (to count the schedule's steps) and never loads the loader's own saved state into it after
        that: the resume point goes in here, where the loader is made.
        """
        self._resume_point = dict(state["train_loader"]) if state.get("train_loader") else None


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

    def check_sources(self) -> None:
        """Nothing to check: a missing preset is rendered (:meth:`prepare_data`)."""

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

    def _official_data(self) -> bool:
        return False  # generated stand-ins, never the paper's data
