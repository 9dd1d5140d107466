"""Spherical sweep: the panorama's rays, the swept inverse depths and each camera's sampling grids.

The panorama is equirectangular, ``H x W``, latitude from ``-phi_deg`` (top row) to ``+phi_deg`` (bottom row) and
longitude over 360 deg with column ``W/2`` looking along the rig's ``+z`` (the front camera's axis), column ``3W/4``
along ``+x`` (right) and column ``W/4`` along ``-x`` (left); ``+y`` points down. Depth here is the distance from the
rig centre along the ray (the radius of the sweep sphere), and inverse depth is in 1/m.
"""

from __future__ import annotations

import hashlib
import math
import os
import sys
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from romnistereo.atomic import atomic_write

from romnistereo.geometry.rig import Rig

#: The official tools' default maximum depth is 1/machine-epsilon: the far end of the sweep is (nearly) infinity.
DEFAULT_MAX_DEPTH = 1.0 / sys.float_info.epsilon
#: Sentinel grid value for a sample outside a camera's FoV (grid_sample then reads zeros there).
OUTSIDE_FOV = -2.0
#: Bump when the grid layout or its computation changes, so caches written by older code are not reused.
GRID_FORMAT_VERSION = 1


def spherical_rays(
    height: int, width: int, phi_deg: float = 45.0, dtype: torch.dtype = torch.float64
) -> torch.Tensor:
    """Unit rays of the equirectangular panorama.

    Args:
        height, width: panorama size in pixels.
        phi_deg: latitude of the bottom row (deg); the top row is at ``-phi_deg``.

    Returns:
        [height, width, 3] unit vectors in the rig frame.
    """
    cols = torch.arange(width, dtype=torch.float64)
    rows = torch.arange(height, dtype=torch.float64)
    lon = (cols - width / 2.0) / (width / 2.0) * math.pi + math.pi / 2.0
    half_h = (height - 1) / 2.0
    lat = (rows - half_h) / half_h * math.radians(phi_deg) if height > 1 else torch.zeros(1, dtype=torch.float64)
    lat, lon = torch.meshgrid(lat, lon, indexing="ij")
    rays = torch.stack((-torch.cos(lat) * torch.cos(lon), torch.sin(lat), torch.cos(lat) * torch.sin(lon)), dim=-1)
    return rays.to(dtype)


@dataclass(frozen=True)
class SweepSpec:
    """What the sweep looks like, independent of the calibration.

    Attributes:
        equirect_size: ``(H, W)`` of the full-resolution output panorama.
        num_invdepth: ``N``, the number of swept inverse depths (192 in the paper).
        phi_deg: latitude range of the panorama, +-phi_deg (45 in the paper).
        num_downsample: grids are built at ``1/2**num_downsample`` resolution with every ``2**k``-th depth.
        max_depth: far end of the sweep (m); the official default is effectively infinity.
    """

    equirect_size: tuple[int, int] = (160, 640)
    num_invdepth: int = 192
    phi_deg: float = 45.0
    num_downsample: int = 1
    max_depth: float = DEFAULT_MAX_DEPTH

    def __post_init__(self) -> None:
        h, w = self.equirect_size
        f = 2**self.num_downsample
        if h % f or w % f or self.num_invdepth % f:
            raise ValueError(
                f"equirect_size {list(self.equirect_size)} and num_invdepth {self.num_invdepth} must be divisible "
                f"by 2**num_downsample = {f}"
            )

    @property
    def grid_shape(self) -> tuple[int, int, int, int, int]:
        """``(4, H/2^k, W/2^k, N/2^k, 2)``."""
        f = 2**self.num_downsample
        h, w = self.equirect_size
        return (4, h // f, w // f, self.num_invdepth // f, 2)


def invdepths(num_invdepth: int, min_depth: float, max_depth: float = DEFAULT_MAX_DEPTH) -> torch.Tensor:
    """[N] float64 inverse depths (1/m), uniform from ``1/max_depth`` to ``1/min_depth``."""
    return torch.linspace(1.0 / max_depth, 1.0 / min_depth, num_invdepth, dtype=torch.float64)


@dataclass(frozen=True)
class InvDepthScale:
    """Conversion between inverse depth (1/m) and the sweep's inverse-depth index ``0..N-1``."""

    num_invdepth: int
    min_depth: float
    max_depth: float = DEFAULT_MAX_DEPTH

    @property
    def min_invdepth(self) -> float:
        return 1.0 / self.max_depth

    @property
    def max_invdepth(self) -> float:
        return 1.0 / self.min_depth

    @property
    def step(self) -> float:
        return (self.max_invdepth - self.min_invdepth) / (self.num_invdepth - 1)

    def to_index(self, invdepth):  # noqa: ANN001, ANN201 - works on tensors and arrays alike
        """Inverse depth (1/m) -> index (float, same shape and type)."""
        return (invdepth - self.min_invdepth) / self.step

    def to_invdepth(self, index):  # noqa: ANN001, ANN201
        """Index -> inverse depth (1/m)."""
        return self.min_invdepth + index * self.step


def build_sweep_grids(rig: Rig, spec: SweepSpec) -> torch.Tensor:
    """Every camera's sampling grid for the half-resolution sweep.

    For panorama pixel ``(i, j)`` and sweep sample ``n`` the point ``ray(i, j) / d[2^k n]`` is projected into each
    camera; the pixel is normalised as ``F.grid_sample(align_corners=True)`` expects against the full fisheye image
    size (``x`` = column, ``y`` = row), clipped to ``[-2, 1]`` as the official tools do, and set to ``-2`` (both
    coordinates) where the point lies outside the camera's FoV.

    Returns:
        [4, H/2^k, W/2^k, N/2^k, 2] float32.
    """
    _, h, w, n, _ = spec.grid_shape
    factor = 2**spec.num_downsample
    rays = spherical_rays(h, w, spec.phi_deg)  # [h, w, 3]
    depths = 1.0 / invdepths(spec.num_invdepth, rig.min_depth, spec.max_depth)[::factor][:n]  # [n]
    grids = torch.empty(spec.grid_shape, dtype=torch.float32)
    # Depth chunks keep the float64 temporaries in cache; one big pass is several times slower on 2 cores.
    chunk = max(1, (1 << 18) // (h * w))
    for i, cam in enumerate(rig.cameras):
        to_cam = cam.rig2cam
        # X_cam = R (depth * ray) + t: rotate the rays once, then scale per depth.
        dirs = (rays @ to_cam.rotation.T).permute(2, 0, 1)[..., None]  # [3, h, w, 1]
        t = to_cam.translation.tolist()
        sx, sy = 2.0 / (cam.width - 1), 2.0 / (cam.height - 1)
        for d0 in range(0, n, chunk):
            dep = depths[d0 : d0 + chunk]
            col, row, valid = cam.project_xyz(dirs[0] * dep + t[0], dirs[1] * dep + t[1], dirs[2] * dep + t[2])
            out = grids[i, :, :, d0 : d0 + chunk]
            out[..., 0] = col.mul_(sx).sub_(1.0).masked_fill_(~valid, OUTSIDE_FOV).clamp_(OUTSIDE_FOV, 1.0)
            out[..., 1] = row.mul_(sy).sub_(1.0).masked_fill_(~valid, OUTSIDE_FOV).clamp_(OUTSIDE_FOV, 1.0)
    return grids


def default_cache_dir() -> Path:
    """``$ROMNI_CACHE_DIR``, else ``$XDG_CACHE_HOME/romnistereo``, else ``~/.cache/romnistereo``."""
    if os.environ.get("ROMNI_CACHE_DIR"):
        return Path(os.environ["ROMNI_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "romnistereo"


def grid_cache_key(rig: Rig, spec: SweepSpec) -> str:
    """Digest of the calibration, the sweep spec and the grid format: a changed input never hits an old file."""
    text = f"v{GRID_FORMAT_VERSION}|{rig.fingerprint()}|{sorted(asdict(spec).items())}"
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def load_or_build_sweep_grids(rig: Rig, spec: SweepSpec, cache_dir: str | Path | None = None) -> torch.Tensor:
    """:func:`build_sweep_grids`, cached on disk under ``cache_dir/sweep_grids`` (see :func:`default_cache_dir`).

    The file name is :func:`grid_cache_key`; files are written to a temporary name and renamed into place, so a
    concurrent reader never sees a partial file. An unreadable cache file is rebuilt.
    """
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = root / "sweep_grids" / f"{grid_cache_key(rig, spec)}.npy"
    if path.is_file():
        try:
            arr = np.load(path, allow_pickle=False)
            if tuple(arr.shape) == spec.grid_shape and arr.dtype == np.float32:
                return torch.from_numpy(arr)
            warnings.warn(f"{path}: cached sweep grid has shape {arr.shape}, expected {spec.grid_shape}; rebuilding")
        except (OSError, ValueError) as err:
            warnings.warn(f"{path}: unreadable cached sweep grid ({err}); rebuilding")
    grids = build_sweep_grids(rig, spec)
    with atomic_write(path) as tmp, open(tmp, "wb") as f:
        np.save(f, grids.numpy(), allow_pickle=False)
    return grids
