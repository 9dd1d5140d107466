"""The OmniMVS-layout dataset: four fisheye images per frame and, where present, the GT inverse-depth panorama.

A dataset folder holds ``config.yaml`` (see :mod:`romnistereo.geometry.rig`), the images ``dataset.img_fmt %
(camera 1..4, frame)`` and the ground truth ``omnidepth_gt_<W>/%05d.tiff % (W, frame)`` (``dataset.gt_depth_fmt``
overrides the pattern), float32 inverse depth (1/m) over ``W x W/2``, cropped here to the configured latitude range.

Conventions follow the official loader (``dataset.py``): see :mod:`romnistereo.data.transforms` for the images and
:func:`gt_to_index` for the GT. Decisions where the official code has none:

* No GT (``require_gt=False`` and the file absent): ``gt`` is NaN-filled and ``valid`` all False, ``has_gt`` False,
  so every sample has the same keys and the default collate works; a loss or metric masked by ``valid`` ignores it.
* NaN or inf in a GT file is corrupt data: :class:`~romnistereo.data.io.DataFileError` naming the file and the count.
* The dataset folder is never written to: a missing mask file is computed from the calibration in memory.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import yaml

from romnistereo.data.io import DataFileError, read_image, read_invdepth
from romnistereo.data.loading import split_index
from romnistereo.data.splits import (
    SPLIT_NAMES,
    DatasetSplit,
    ValidationHoldout,
    format_frames,
    parse_synthetic_splits,
    real_split,
    resolve_split,
)
from romnistereo.data.transforms import AugmentOptions, augment_images, preprocess_images, to_rgb
from romnistereo.geometry import (
    DEFAULT_MAX_DEPTH,
    ConfigError,
    InvDepthScale,
    Rig,
    SweepSpec,
    load_or_build_sweep_grids,
    load_rig,
)

#: The official GT file pattern, formatted with (panorama width, frame).
DEFAULT_GT_FMT = "omnidepth_gt_%d/%05d.tiff"
#: Inverse depth (1/m) below which a GT pixel counts as "infinitely" far (1000 m), as the official loader.
FINITE_INVDEPTH = 1e-3
#: Index of GT pixels removed as noise (invalid).
INVALID_INDEX = -1.0
#: How many missing files an error message lists.
_LIST_LIMIT = 5


# ---------------------------------------------------------------------------------------------- ground truth


def crop_gt_rows(invdepth: np.ndarray, height: int, path: Path | str = "GT") -> np.ndarray:
    """The middle ``height`` rows of a full-sphere GT map (offset ``round((gt_h - height) / 2)``, the official).

    Args:
        invdepth: [gt_h, W] inverse depth (1/m).
        height: panorama height H.

    Returns:
        [H, W] view of the input.
    """
    gt_h = invdepth.shape[0]
    if gt_h < height:
        raise DataFileError(f"{path}: GT has {gt_h} rows, fewer than the panorama height {height}; wrong GT folder?")
    if gt_h == height:
        return invdepth
    top = int(round((gt_h - height) / 2.0))  # Python rounds half to even, as the official int(round(...))
    return invdepth[top : top + height]


def binary_closing(mask: np.ndarray, win: int = 5) -> np.ndarray:
    """Binary closing with a ``win x win`` square, matching ``scipy.ndimage.binary_closing``'s defaults.

    scipy treats the outside of the image as False for both the dilation and the erosion (``border_value=0``), so
    the closing is False within ``win // 2`` pixels of the border. OpenCV's ``morphologyEx`` default border would
    instead leave the erosion unaffected by the border, so dilation and erosion are run with an explicit constant-0
    border. Args: mask [H, W] bool. Returns [H, W] bool.
    """
    kernel = np.ones((win, win), np.uint8)
    src = mask.astype(np.uint8)
    dilated = cv2.dilate(src, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return cv2.erode(dilated, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)


def infinite_holes(invdepth: np.ndarray, win: int = 5, threshold: float = FINITE_INVDEPTH) -> np.ndarray:
    """[H, W] bool: "infinitely far" pixels (inverse depth < ``threshold``) enclosed by the closing of the finite
    ones, i.e. small far-away holes in near surfaces, which the official loader treats as GT noise."""
    finite = invdepth >= threshold
    return ~finite & binary_closing(finite, win)


def gt_to_index(
    invdepth: np.ndarray, scale: InvDepthScale, remove_noise: bool = True, win: int = 5
) -> tuple[np.ndarray, np.ndarray]:
    """GT inverse depth -> sweep index and valid mask (the official ``loadGTInvdepthIndex`` + ``valid``).

    Args:
        invdepth: [H, W] float inverse depth (1/m), already cropped.
        scale: the sweep's inverse-depth scale.
        remove_noise: set :func:`infinite_holes` to :data:`INVALID_INDEX`.

    Returns:
        index: [H, W] float32 ``(invdepth - min_invdepth) / step``, -1 at removed holes.
        valid: [H, W] bool, ``0 <= index <= N`` (the official bound is N, not N-1). An inverse depth of exactly
        0 maps to ``-min_invdepth / step`` (about -1e-15), hence invalid, as in the official loader.
    """
    index = scale.to_index(invdepth.astype(np.float64)).astype(np.float32)
    if remove_noise:
        index[infinite_holes(invdepth, win)] = INVALID_INDEX
    valid = (index >= 0) & (index <= scale.num_invdepth)
    return index, valid


# ---------------------------------------------------------------------------------------------- dataset


@dataclass(frozen=True)
class OmniMVSOptions:
    """How samples are produced.

    Attributes:
        equirect_size: ``(H, W)`` of the GT / output panorama (px); W also names the GT folder.
        num_invdepth: ``N`` swept inverse depths.
        phi_deg: latitude range +-phi_deg of the panorama (deg).
        num_downsample: resolution factor ``2**k`` of the sweep grids.
        max_depth: far end of the sweep (m); ``min_depth`` comes from the config.
        use_rgb: three input channels (else grey by truncated channel mean).
        augment: apply :func:`~romnistereo.data.transforms.augment_images` (training only).
        augmentation: its settings.
        seed: base seed of the augmentations; a sample's generator is seeded by ``(seed, epoch, frame)``.
        require_gt: every frame must have GT (checked at construction); otherwise missing GT gives NaN / invalid.
        return_raw: add ``raw_images`` (the uint8 images after augmentation) to each sample.
        holdout: how ``split='train'`` / ``'val'`` carve validation frames out of the official train split.
        grids_name: the dataset whose sweep grids sweep these frames (the sample's ``grids``); None = this one.
        remove_gt_noise: mark infinite holes invalid (official default True).
        morph_win_size: closing window of the hole removal (official 5).
    """

    equirect_size: tuple[int, int] = (160, 640)
    num_invdepth: int = 192
    phi_deg: float = 45.0
    num_downsample: int = 1
    max_depth: float = DEFAULT_MAX_DEPTH
    use_rgb: bool = False
    augment: bool = False
    augmentation: AugmentOptions = field(default_factory=AugmentOptions)
    seed: int = 0
    require_gt: bool = False
    return_raw: bool = False
    holdout: ValidationHoldout = field(default_factory=ValidationHoldout)
    grids_name: str | None = None
    remove_gt_noise: bool = True
    morph_win_size: int = 5

    @property
    def sweep_spec(self) -> SweepSpec:
        return SweepSpec(
            equirect_size=tuple(self.equirect_size),  # type: ignore[arg-type]
            num_invdepth=self.num_invdepth,
            phi_deg=self.phi_deg,
            num_downsample=self.num_downsample,
            max_depth=self.max_depth,
        )


def check_dataset_root(root: Path) -> Path:
    """``root`` when it is a dataset folder with a ``config.yaml``; a :class:`DataFileError` naming what is missing."""
    if not root.exists():
        raise DataFileError(
            f"{root}: dataset folder not found; pass the folder that holds config.yaml and cam1..cam4 "
            "(e.g. <data_root>/omnithings), or generate a synthetic one with romni-synth"
        )
    if not root.is_dir():
        raise DataFileError(f"{root}: not a folder; pass the dataset folder that holds config.yaml and cam1..cam4")
    if not (root / "config.yaml").is_file():
        raise DataFileError(
            f"{root / 'config.yaml'}: no config.yaml in the dataset folder {root}; an OmniMVS-layout folder needs one "
            "(the real datasets ship it; copy it from the dataset release or regenerate the synthetic data)"
        )
    return root


def _frame_list(frames: Sequence[int], root: Path) -> tuple[int, ...]:
    out = []
    for f in frames:
        if isinstance(f, (bool, np.bool_)) or not isinstance(f, (int, np.integer)):
            raise TypeError(f"{root}: frame numbers must be integers, got {f!r}")
        out.append(int(f))
    return tuple(out)


class _DirListing:
    """Existence checks by listing each folder once (tens of thousands of frames stat in well under a second)."""

    def __init__(self) -> None:
        self._names: dict[str, frozenset[str]] = {}

    def exists(self, path: Path) -> bool:
        parent = str(path.parent)
        if parent not in self._names:
            try:
                self._names[parent] = frozenset(os.listdir(parent))
            except OSError:
                self._names[parent] = frozenset()
        return path.name in self._names[parent]


class OmniMVSDataset(torch.utils.data.Dataset):
    """Frames of one OmniMVS-layout dataset folder as network-ready samples.

    Each sample is a dict:

    * ``images``: [4, C, H_img, W_img] float32, C = 1 grey / 3 RGB, normalised inside each camera's FoV, 0 outside;
    * ``gt``: [H, W] float32 GT inverse-depth index (``0..N-1`` for depths in range, -1 at removed holes, NaN when
      the frame has no GT);
    * ``valid``: [H, W] bool, where ``gt`` may be used (all False without GT);
    * ``has_gt``: bool; ``frame``: int (1-based frame number); ``dataset``: str (the dataset name);
    * ``grids``: str, the name of the sweep grids to run the frame with (the dataset's own unless
      ``options.grids_name`` says otherwise);
    * ``raw_images`` (with ``return_raw``): [4, H_img, W_img, 3] uint8, the images after augmentation, grey tiled.

    An item is an index, or an ``(index, epoch)`` pair (what :class:`~romnistereo.data.loading.EpochSampler`
    yields): the augmentation of a frame is drawn from ``(options.seed, epoch, frame)`` only; a plain index uses the
    epoch of :meth:`set_epoch`.

    Args:
        root: the dataset folder (holds ``config.yaml``).
        frames: frame numbers, or a split name: one of ``train``, ``val``, ``test``, ``train_full`` (from the
            config's ``synthetic.splits`` if present, else the real splits by dataset name) or ``all``
            (``dataset.start..end`` step ``dataset.step`` of the config).
        options: see :class:`OmniMVSOptions`.
        name: dataset name for the real splits and the samples; defaults to the folder name, lower-cased.

    Raises:
        DataFileError: missing folder, config.yaml, camera folder or image / GT files (listed with a count).
        ConfigError: a malformed config.yaml (names the key).
        UnknownDatasetError: a split name for a dataset without a known split.
        ValueError: an empty frame list.
    """

    def __init__(
        self,
        root: str | Path,
        frames: str | Sequence[int] = "train",
        options: OmniMVSOptions | None = None,
        name: str | None = None,
    ) -> None:
        super().__init__()
        self._root = check_dataset_root(Path(root))
        self._options = options if options is not None else OmniMVSOptions()
        config_path = self._root / "config.yaml"
        self._rig = load_rig(config_path)
        self._name = (name or self._root.resolve().name).lower()
        self._spec = self._options.sweep_spec  # validates divisibility early
        self._scale = InvDepthScale(self._options.num_invdepth, self._rig.min_depth, self._options.max_depth)
        self._img_fmt = str(self._rig.dataset["img_fmt"])
        self._gt_fmt = str(self._rig.dataset.get("gt_depth_fmt", DEFAULT_GT_FMT))
        try:
            self._gt_fmt % (1, 1)
        except (TypeError, ValueError) as err:
            raise ConfigError(
                f"{config_path}: 'dataset.gt_depth_fmt' {self._gt_fmt!r} must format (panorama width, frame)"
            ) from err
        self._split_source = self._read_synthetic_splits(config_path)
        self._split = frames if isinstance(frames, str) else None
        self._frames = self._resolve_frames(frames)
        self._epoch = 0
        self._check_files()
        self._invalid_masks = self._load_invalid_masks()

    # ------------------------------------------------------------------ construction helpers

    def _read_synthetic_splits(self, config_path: Path) -> DatasetSplit | None:
        document = yaml.safe_load(config_path.read_text())  # load_rig already validated it
        return parse_synthetic_splits(document, config_path)

    def _resolve_frames(self, frames: str | Sequence[int]) -> tuple[int, ...]:
        if isinstance(frames, str):
            key = frames.strip().lower()
            if key == "all":
                ds = self._rig.dataset
                try:
                    start, step, end = int(ds.get("start", 1)), int(ds.get("step", 1)), int(ds["end"])
                except (KeyError, TypeError, ValueError) as err:
                    raise ConfigError(
                        f"{self._root / 'config.yaml'}: split 'all' needs integer 'dataset.start', 'dataset.step' "
                        "and 'dataset.end'"
                    ) from err
                resolved = tuple(range(start, end + 1, max(step, 1)))
            elif key in SPLIT_NAMES:
                source = self._split_source if self._split_source is not None else real_split(self._name)
                resolved = resolve_split(key, source, self._options.holdout)
            else:
                raise ValueError(f"{self._root}: unknown split '{frames}'; expected {', '.join(SPLIT_NAMES)}, all")
        else:
            resolved = _frame_list(frames, self._root)
        if not resolved:
            what = f"split '{frames}'" if isinstance(frames, str) else "the frame list"
            hint = (
                " (the validation hold-out is empty: raise holdout.fraction or give the dataset more train frames)"
                if isinstance(frames, str) and frames.strip().lower() == "val"
                else ""
            )
            raise ValueError(f"{self._root}: {what} of dataset '{self._name}' has no frames{hint}")
        return resolved

    def _check_files(self) -> None:
        """Camera folders, every frame's four images and (with ``require_gt``) its GT must exist."""
        first = self._frames[0]
        cam_dirs = [self.image_path(first, cam).parent for cam in range(4)]
        missing_dirs = [str(d) for d in cam_dirs if not d.is_dir()]
        if missing_dirs:
            raise DataFileError(
                f"{self._root}: camera folder(s) missing: {', '.join(missing_dirs)}; expected four folders from "
                f"'dataset.img_fmt' = {self._img_fmt!r} in config.yaml"
            )
        listing = _DirListing()
        missing: list[Path] = []
        bad_frames: list[int] = []
        for f in self._frames:
            paths = [self.image_path(f, cam) for cam in range(4)]
            if self._options.require_gt:
                paths.append(self.gt_path(f))
            absent = [p for p in paths if not listing.exists(p)]
            if absent:
                missing.extend(absent)
                bad_frames.append(f)
        if missing:
            shown = ", ".join(str(p) for p in missing[:_LIST_LIMIT])
            raise DataFileError(
                f"{self._root}: {len(missing)} file(s) missing for {len(bad_frames)} of {len(self._frames)} requested "
                f"frame(s) (frames {format_frames(bad_frames)}); first missing: {shown}. Check the frame numbers, "
                f"'dataset.img_fmt' = {self._img_fmt!r}"
                + (f" and the GT folder ({self._gt_fmt % (self._spec.equirect_size[1], first)})" if self._options.require_gt else "")
            )

    def _load_invalid_masks(self) -> np.ndarray:
        """[4, H_img, W_img] bool, True outside each camera's FoV: the config's mask file, else the calibration."""
        masks = []
        for cam in self._rig.cameras:
            mask_file = self._root / cam.invalid_mask_file if cam.invalid_mask_file else None
            if mask_file is not None and mask_file.is_file():
                img = read_image(mask_file, expected_size=cam.image_size)
                mask = img.any(axis=2) if img.ndim == 3 else img > 0
            else:
                mask = cam.invalid_mask().numpy()  # computed in memory: never write into the user's dataset folder
            if mask.all():
                where = mask_file if mask_file is not None and mask_file.is_file() else f"camera {cam.cam_id}'s calibration"
                raise DataFileError(f"{where}: the invalid mask covers the whole image; no pixel is inside the FoV")
            masks.append(mask)
        return np.stack(masks)

    # ------------------------------------------------------------------ accessors

    @property
    def root(self) -> Path:
        return self._root

    @property
    def name(self) -> str:
        """Dataset name (lower case): the folder name unless given."""
        return self._name

    @property
    def rig(self) -> Rig:
        return self._rig

    @property
    def scale(self) -> InvDepthScale:
        """Inverse depth (1/m) <-> sweep index of this dataset and options."""
        return self._scale

    @property
    def spec(self) -> SweepSpec:
        return self._spec

    @property
    def options(self) -> OmniMVSOptions:
        return self._options

    @property
    def frames(self) -> tuple[int, ...]:
        """The frame numbers, in sample order."""
        return self._frames

    @property
    def split(self) -> str | None:
        """The split name it was built from, or None for an explicit frame list."""
        return self._split

    @property
    def invalid_masks(self) -> np.ndarray:
        """[4, H_img, W_img] bool, True outside each camera's FoV."""
        return self._invalid_masks

    def image_path(self, frame: int, cam: int) -> Path:
        """Image of 0-based camera ``cam`` (file number ``cam + 1``) at ``frame``."""
        return self._root / (self._img_fmt % (cam + 1, frame))

    def gt_path(self, frame: int) -> Path:
        return self._root / (self._gt_fmt % (self._spec.equirect_size[1], frame))

    def sweep_grids(self, cache_dir: str | Path | None = None) -> torch.Tensor:
        """[4, H/2^k, W/2^k, N/2^k, 2] float32 sampling grids (cached under ``cache_dir``, never the dataset)."""
        return load_or_build_sweep_grids(self._rig, self._spec, cache_dir)

    def set_epoch(self, epoch: int) -> None:
        """The epoch of items given as plain indices (direct use; a training loader passes the epoch per item)."""
        self._epoch = int(epoch)

    def rng(self, frame: int, epoch: int | None = None) -> np.random.Generator:
        """The augmentation generator of ``frame`` in ``epoch`` (default: :meth:`set_epoch`'s): seeded by
        ``(seed, epoch, frame)`` alone, so independent of workers, ranks and sample order."""
        epoch = self._epoch if epoch is None else int(epoch)
        return np.random.default_rng(np.random.SeedSequence([self._options.seed, epoch, frame]))

    # ------------------------------------------------------------------ loading

    def load_raw_images(self, frame: int) -> list[np.ndarray]:
        """The four images as stored: [H_img, W_img] grey or [H_img, W_img, 3] RGB uint8 (size-checked)."""
        size = self._rig.image_size
        return [read_image(self.image_path(frame, cam), expected_size=size) for cam in range(4)]

    def load_gt(self, frame: int) -> tuple[np.ndarray, np.ndarray] | None:
        """``(index [H, W] float32, valid [H, W] bool)`` of ``frame``, or None when it has no GT file."""
        path = self.gt_path(frame)
        if not path.is_file():
            if self._options.require_gt:
                raise DataFileError(f"{path}: ground-truth file not found (require_gt is set)")
            return None
        h, w = self._spec.equirect_size
        invdepth = read_invdepth(path)
        if invdepth.shape[1] != w:
            raise DataFileError(f"{path}: GT is {invdepth.shape[1]} px wide, expected the panorama width {w}")
        bad = ~np.isfinite(invdepth)
        if bad.any():
            n_nan = int(np.isnan(invdepth).sum())
            raise DataFileError(
                f"{path}: GT contains {int(bad.sum())} non-finite value(s) ({n_nan} NaN, {int(bad.sum()) - n_nan} inf); "
                "the file is corrupt: regenerate it or drop the frame"
            )
        invdepth = crop_gt_rows(invdepth, h, path)
        return gt_to_index(invdepth, self._scale, self._options.remove_gt_noise, self._options.morph_win_size)

    def load_sample(self, frame: int, epoch: int | None = None) -> dict[str, Any]:
        """The sample of ``frame`` with the augmentation of ``epoch`` (see the class docstring)."""
        raw = self.load_raw_images(frame)
        if self._options.augment:
            raw = augment_images(raw, self.rng(frame, epoch), self._options.augmentation)
        images = preprocess_images(raw, self._invalid_masks, self._options.use_rgb)
        h, w = self._spec.equirect_size
        gt = self.load_gt(frame)
        if gt is None:
            index, valid = np.full((h, w), np.nan, np.float32), np.zeros((h, w), bool)
        else:
            index, valid = gt
        sample: dict[str, Any] = {
            "images": torch.from_numpy(images),
            "gt": torch.from_numpy(index),
            "valid": torch.from_numpy(valid),
            "has_gt": gt is not None,
            "frame": int(frame),
            "dataset": self._name,
            "grids": self._options.grids_name or self._name,
        }
        if self._options.return_raw:
            sample["raw_images"] = torch.from_numpy(np.stack([to_rgb(img) for img in raw]))
        return sample

    def __len__(self) -> int:
        return len(self._frames)

    def __getitem__(self, item: int | tuple[int, int]) -> dict[str, Any]:
        index, epoch = split_index(item)
        return self.load_sample(self._frames[index], epoch)

    def __repr__(self) -> str:
        what = f"split={self._split!r}" if self._split else "frames=[...]"
        return f"OmniMVSDataset({str(self._root)!r}, {what}, n={len(self)}, name={self._name!r})"
