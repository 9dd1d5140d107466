"""The four-camera rig of an OmniMVS dataset folder, parsed from its ``config.yaml``.

The file has three sections (the real datasets' layout, which the official loaders read):

* ``config.omnimvs_sweep_min_depth``: the sweep's minimum depth (m);
* ``dataset``: ``img_fmt`` (e.g. ``cam%d/%04d.png``, formatted with the camera number and the frame), ``start``,
  ``step``, ``end`` and other keys the official tools ignore or use for bookkeeping;
* ``cameras``: four OCam cameras (front, right, back, left) with ``poly``, ``inv_poly``, ``center``, ``affine``,
  ``image_size``, ``invalid_mask``, ``pose`` (camera-to-rig) and ``max_fov``.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from romnistereo.geometry.ocam import OcamCamera

NUM_CAMERAS = 4
CAMERA_NAMES = ("front", "right", "back", "left")


class ConfigError(ValueError):
    """A dataset ``config.yaml`` that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class Rig:
    """Four OCam cameras and the dataset keys of one OmniMVS ``config.yaml``.

    Attributes:
        cameras: the four cameras in file order (front, right, back, left).
        min_depth: the sweep's minimum depth (m), ``config.omnimvs_sweep_min_depth``.
        dataset: the ``dataset`` section as read (``img_fmt``, ``start``, ``step``, ``end``, ...).
        source: the file it was read from, if any.
    """

    cameras: tuple[OcamCamera, ...]
    min_depth: float
    dataset: dict[str, Any] = field(default_factory=dict, hash=False, compare=False)
    source: Path | None = field(default=None, hash=False, compare=False)

    @property
    def image_size(self) -> tuple[int, int]:
        """``(height, width)`` shared by the four cameras."""
        return self.cameras[0].image_size

    def fingerprint(self) -> str:
        """A digest of everything that changes the geometry (cameras and min depth), for cache keys."""
        payload = {"min_depth": self.min_depth, "cameras": [c.to_config() for c in self.cameras]}
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()

    def scaled(self, factor: float) -> "Rig":
        """The rig with every image resized by ``factor``."""
        return Rig(tuple(c.scaled(factor) for c in self.cameras), self.min_depth, dict(self.dataset), None)

    def to_config(self) -> dict[str, Any]:
        """An OmniMVS ``config.yaml`` document (a plain dict) describing this rig."""
        return {
            "config": {"omnimvs_sweep_min_depth": float(self.min_depth)},
            "dataset": dict(self.dataset),
            "cameras": [c.to_config() for c in self.cameras],
        }


def _require(mapping: Any, key: str, where: str, path: Path) -> Any:
    if not isinstance(mapping, dict) or key not in mapping:
        raise ConfigError(f"{path}: missing key '{where}{key}'; add it as in an OmniMVS config.yaml")
    return mapping[key]


def _floats(value: Any, key: str, path: Path, length: int | None = None) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, (int, float)) for v in value):
        raise ConfigError(f"{path}: '{key}' must be a list of numbers, got {value!r}")
    if length is not None and len(value) != length:
        raise ConfigError(f"{path}: '{key}' must have {length} numbers, got {len(value)}: {value!r}")
    return tuple(float(v) for v in value)


def _polynomial(value: Any, key: str, path: Path) -> tuple[float, ...]:
    values = _floats(value, key, path)
    if len(values) < 2:
        raise ConfigError(f"{path}: '{key}' must list its coefficient count then the coefficients, got {value!r}")
    count, coeffs = int(values[0]), values[1:]
    if count != len(coeffs):
        # The official tools only warn here and use what is listed; so do we, loudly.
        warnings.warn(f"{path}: '{key}' declares {count} coefficients but lists {len(coeffs)}; using the listed ones")
    return coeffs


def parse_camera(entry: Any, index: int, path: Path) -> OcamCamera:
    """Parse ``cameras[index]`` of a config file into an :class:`OcamCamera`."""
    where = f"cameras[{index}]."
    if not isinstance(entry, dict):
        raise ConfigError(f"{path}: 'cameras[{index}]' must be a mapping, got {entry!r}")
    model = entry.get("model", "ocam")
    if model != "ocam":
        raise ConfigError(f"{path}: '{where}model' is {model!r}; only 'ocam' cameras are supported")
    size = _floats(_require(entry, "image_size", where, path), where + "image_size", path, 2)
    if min(size) <= 0:
        raise ConfigError(f"{path}: '{where}image_size' must be positive [height, width], got {list(size)}")
    affine = _floats(_require(entry, "affine", where, path), where + "affine", path, 3)
    if abs(affine[0] - affine[1] * affine[2]) < 1e-12:
        raise ConfigError(f"{path}: '{where}affine' {list(affine)} is singular (c - d*e == 0)")
    return OcamCamera(
        cam_id=int(entry.get("cam_id", index + 1)),
        poly=_polynomial(_require(entry, "poly", where, path), where + "poly", path),
        inv_poly=_polynomial(_require(entry, "inv_poly", where, path), where + "inv_poly", path),
        center=_floats(_require(entry, "center", where, path), where + "center", path, 2),  # type: ignore[arg-type]
        affine=affine,  # type: ignore[arg-type]
        image_size=(int(size[0]), int(size[1])),
        max_fov_deg=_floats([_require(entry, "max_fov", where, path)], where + "max_fov", path, 1)[0],
        pose=_floats(_require(entry, "pose", where, path), where + "pose", path, 6),
        invalid_mask_file=str(entry.get("invalid_mask", "") or ""),
        img_dir=str(entry.get("img_dir", f"cam{index + 1}")),
    )


def parse_rig(document: Any, path: Path) -> Rig:
    """Validate a loaded ``config.yaml`` document and build the :class:`Rig`."""
    if not isinstance(document, dict):
        raise ConfigError(f"{path}: expected a mapping with 'config', 'dataset' and 'cameras', got {type(document).__name__}")
    min_depth = _require(_require(document, "config", "", path), "omnimvs_sweep_min_depth", "config.", path)
    if not isinstance(min_depth, (int, float)) or min_depth <= 0:
        raise ConfigError(f"{path}: 'config.omnimvs_sweep_min_depth' must be a positive number (m), got {min_depth!r}")
    dataset = _require(document, "dataset", "", path)
    if not isinstance(dataset, dict):
        raise ConfigError(f"{path}: 'dataset' must be a mapping, got {dataset!r}")
    img_fmt = _require(dataset, "img_fmt", "dataset.", path)
    try:
        str(img_fmt) % (1, 1)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{path}: 'dataset.img_fmt' {img_fmt!r} must format (camera, frame), e.g. 'cam%d/%04d.png'") from err
    cameras = _require(document, "cameras", "", path)
    if not isinstance(cameras, list) or len(cameras) != NUM_CAMERAS:
        n = len(cameras) if isinstance(cameras, list) else type(cameras).__name__
        raise ConfigError(f"{path}: 'cameras' must list {NUM_CAMERAS} cameras (front, right, back, left), got {n}")
    parsed = tuple(parse_camera(entry, i, path) for i, entry in enumerate(cameras))
    sizes = {c.image_size for c in parsed}
    if len(sizes) != 1:
        raise ConfigError(f"{path}: the four cameras must share one 'image_size', got {sorted(sizes)}")
    return Rig(parsed, float(min_depth), dict(dataset), path)


def load_rig(path: str | Path) -> Rig:
    """Read an OmniMVS ``config.yaml`` (or a dataset folder containing one).

    Raises:
        ConfigError: the file is absent, is not YAML, or lacks or mistypes a key; the message names both.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "config.yaml"
    if not path.is_file():
        raise ConfigError(f"{path}: no such file; a dataset folder in the OmniMVS layout has a config.yaml")
    try:
        document = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: not a readable YAML file ({err})") from err
    return parse_rig(document, path)
