"""Train / validation / test frame splits of the OmniMVS-layout datasets.

Frame numbers are 1-based, as in the file names (``cam1/00001.png`` is frame 1).

* The real datasets use the splits of the official tools (``utils/dbhelper.py``): see :data:`REAL_SPLITS`.
* A synthetic dataset folder lists its splits in ``config.yaml`` under ``synthetic.splits`` as inclusive ranges,
  ``{train: [[first, last], ...], test: [[first, last], ...]}`` (optionally ``val`` too); see
  :func:`parse_synthetic_splits`.
* The platform never validates on the test split: :func:`hold_out_validation` carves a validation part out of
  the train split, deterministically (see its docstring for the rule).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from romnistereo.geometry import ConfigError

#: The split names a dataset understands. ``train`` excludes the held-out validation frames, ``train_full`` is the
#: whole official train split (train + val, for a final run as in the paper).
SPLIT_NAMES = ("train", "val", "test", "train_full")


def _ranges(*pairs: tuple[int, int]) -> tuple[int, ...]:
    """Frames of inclusive ``(first, last)`` ranges, in order."""
    return tuple(f for first, last in pairs for f in range(first, last + 1))


@dataclass(frozen=True)
class DatasetSplit:
    """The official train and test frames of one dataset (1-based, sorted, disjoint)."""

    name: str
    train: tuple[int, ...]
    test: tuple[int, ...]
    #: an explicit validation split (synthetic configs may give one); None -> hold it out of ``train``.
    val: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        parts = {"train": self.train, "test": self.test, "val": self.val or ()}
        seen: dict[int, str] = {}
        for part, frames in parts.items():
            for f in frames:
                if f in seen:
                    raise ValueError(f"split of '{self.name}': frame {f} is in both '{seen[f]}' and '{part}'")
                seen[f] = part


_SUNNY_LIKE = (_ranges((1, 700)), _ranges((701, 1000)))

#: The real datasets' splits, by lower-case dataset name (the official tools' ``__load_train_<name>``).
REAL_SPLITS: dict[str, DatasetSplit] = {
    "omnithings": DatasetSplit("omnithings", _ranges((1, 4096), (5121, 10240)), _ranges((4097, 5120))),
    "omnihouse": DatasetSplit("omnihouse", _ranges((1, 2048)), _ranges((2049, 2560))),
    "sunny": DatasetSplit("sunny", *_SUNNY_LIKE),
    "cloudy": DatasetSplit("cloudy", *_SUNNY_LIKE),
    "sunset": DatasetSplit("sunset", *_SUNNY_LIKE),
}


class UnknownDatasetError(KeyError):
    """A dataset name without a known split; the message lists the known ones."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


def real_split(name: str) -> DatasetSplit:
    """The official split of a real dataset, by name (case-insensitive: ``OmniThings``, ``sunny``, ...).

    Raises:
        UnknownDatasetError: the name is not one of :data:`REAL_SPLITS` (the message lists them).
    """
    key = name.strip().lower()
    if key not in REAL_SPLITS:
        raise UnknownDatasetError(
            f"no known train/test split for dataset '{name}'; known datasets: {', '.join(sorted(REAL_SPLITS))}. "
            "Name the folder after one of them, pass the dataset name explicitly, add a 'synthetic.splits' section "
            "to its config.yaml, or pass an explicit list of frames"
        )
    return REAL_SPLITS[key]


def _parse_ranges(value: Any, key: str, path: Path | str) -> tuple[int, ...]:
    """Inclusive ``[[first, last], ...]`` -> sorted frames; a single ``[first, last]`` pair is accepted too."""
    if isinstance(value, (list, tuple)) and len(value) == 2 and all(isinstance(v, int) for v in value):
        value = [value]
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{path}: '{key}' must be a list of [first, last] frame ranges, got {value!r}")
    frames: list[int] = []
    for item in value:
        ok = (
            isinstance(item, (list, tuple))
            and len(item) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) for v in item)
        )
        if not ok:
            raise ConfigError(f"{path}: '{key}' entries must be [first, last] integer pairs, got {item!r}")
        first, last = item
        if first < 1 or last < first:
            raise ConfigError(f"{path}: '{key}' range {list(item)} must satisfy 1 <= first <= last (inclusive, 1-based)")
        frames.extend(range(first, last + 1))
    if len(set(frames)) != len(frames):
        raise ConfigError(f"{path}: '{key}' ranges overlap")
    return tuple(sorted(frames))


def parse_synthetic_splits(document: Mapping[str, Any], path: Path | str = "config.yaml") -> DatasetSplit | None:
    """The ``synthetic.splits`` section of a loaded ``config.yaml`` document, or None when it has none.

    Args:
        document: the whole YAML document (a mapping with ``config``, ``dataset``, ``cameras``, maybe ``synthetic``).
        path: the file, for error messages.

    Raises:
        ConfigError: the section exists but is malformed, or its parts overlap (names the file and key).
    """
    synthetic = document.get("synthetic") if isinstance(document, Mapping) else None
    if synthetic is None:
        return None
    if not isinstance(synthetic, Mapping) or "splits" not in synthetic:
        raise ConfigError(f"{path}: 'synthetic' must be a mapping with a 'splits' key, got {synthetic!r}")
    splits = synthetic["splits"]
    if not isinstance(splits, Mapping):
        raise ConfigError(f"{path}: 'synthetic.splits' must map train/test to frame ranges, got {splits!r}")
    for part in ("train", "test"):
        if part not in splits:
            raise ConfigError(f"{path}: missing key 'synthetic.splits.{part}' (a list of [first, last] ranges)")
    unknown = set(splits) - {"train", "val", "test"}
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) in 'synthetic.splits': {sorted(unknown)}; expected train, val, test")
    parts = {p: _parse_ranges(splits[p], f"synthetic.splits.{p}", path) for p in splits}
    name = str(synthetic.get("name", Path(path).parent.name or "synthetic"))
    try:
        return DatasetSplit(name, parts["train"], parts["test"], parts.get("val"))
    except ValueError as err:
        raise ConfigError(f"{path}: 'synthetic.splits': {err}") from err


@dataclass(frozen=True)
class ValidationHoldout:
    """How the validation frames are carved out of the train split.

    Attributes:
        fraction: share of the train frames held out (0 disables validation).
        mode: ``"tail"`` holds out the last ``ceil(fraction * n)`` frames of the sorted train split: one contiguous
            block, so consecutive, near-identical frames of a driving sequence (Sunny, Cloudy, Sunset) do not sit
            on both sides of the train/val boundary more than once. ``"every"`` holds out every
            ``round(1/fraction)``-th frame (positions k-1, 2k-1, ... of the sorted list), for datasets of
            independent scenes (OmniThings) where a spread-out sample is more representative.
    """

    fraction: float = 0.1
    mode: Literal["tail", "every"] = "tail"

    def __post_init__(self) -> None:
        if not 0.0 <= self.fraction < 1.0:
            raise ValueError(f"validation fraction must be in [0, 1), got {self.fraction}")
        if self.mode not in ("tail", "every"):
            raise ValueError(f"validation hold-out mode must be 'tail' or 'every', got {self.mode!r}")


def hold_out_validation(
    train: Iterable[int], holdout: ValidationHoldout = ValidationHoldout()
) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Split train frames into ``(train_rest, val)``, deterministically (no RNG; see :class:`ValidationHoldout`).

    Both outputs are sorted and disjoint and together are the input. With at least two frames and a positive
    fraction at least one frame is held out and at least one kept.
    """
    frames = sorted(set(train))
    n = len(frames)
    if holdout.fraction == 0.0 or n < 2:
        return tuple(frames), ()
    if holdout.mode == "tail":
        n_val = min(max(1, math.ceil(holdout.fraction * n)), n - 1)
        return tuple(frames[: n - n_val]), tuple(frames[n - n_val :])
    k = max(2, round(1.0 / holdout.fraction))
    val_pos = set(range(k - 1, n, k)) or {n - 1}
    return (
        tuple(f for i, f in enumerate(frames) if i not in val_pos),
        tuple(f for i, f in enumerate(frames) if i in val_pos),
    )


def resolve_split(
    split: str, dataset_split: DatasetSplit, holdout: ValidationHoldout = ValidationHoldout()
) -> tuple[int, ...]:
    """The frames of ``split`` (one of :data:`SPLIT_NAMES`).

    ``train`` and ``val`` come from :func:`hold_out_validation` of the train split unless the dataset lists an
    explicit ``val`` part; ``test`` is never touched by the hold-out.
    """
    key = split.strip().lower()
    if key not in SPLIT_NAMES:
        raise ValueError(f"unknown split '{split}'; expected one of {', '.join(SPLIT_NAMES)}")
    if key == "test":
        return dataset_split.test
    if dataset_split.val is not None:
        return {
            "train": dataset_split.train,
            "val": dataset_split.val,
            "train_full": tuple(sorted(dataset_split.train + dataset_split.val)),
        }[key]
    if key == "train_full":
        return dataset_split.train
    rest, val = hold_out_validation(dataset_split.train, holdout)
    return rest if key == "train" else val


def format_frames(frames: Sequence[int], limit: int = 8) -> str:
    """``1, 2, 3, ... (N in all)`` for error messages."""
    shown = ", ".join(str(f) for f in frames[:limit])
    return shown + (f", ... ({len(frames)} in all)" if len(frames) > limit else "")
