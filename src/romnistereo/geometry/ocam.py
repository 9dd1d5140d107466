"""Scaramuzza's OCam fisheye model with the conventions of the OmniMVS ``config.yaml``.

Conventions (those of the OmniMVS tools, which the published datasets and weights use):

* Pixel coordinates are ``(x, y) = (column, row)`` in pixels, origin at the centre of the top-left pixel.
* The camera frame has ``+z`` along the optical axis, ``+x`` along image columns, ``+y`` along image rows.
* ``poly`` (the "direct" polynomial, MATLAB ``ss``) gives ``z(rho)`` for a pixel at distance ``rho`` from the
  distortion centre: the ray is ``(x, y, -z(rho))``. ``inv_poly`` gives ``rho(theta)`` where ``theta`` is the
  angle between the ray and the image plane (negative in front of the camera).
* ``center`` is ``[row, column]``; ``affine`` is ``[c, d, e]`` with ``[row', col'] = [[c, d], [e, 1]] [row, col]``.
* Both polynomials are stored in the config with their coefficient count first, then ascending powers.

All computations run in float64: at a 220 deg FoV the polynomials are steep near the rim and float32 loses tenths
of a pixel there.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field, replace

import torch

from romnistereo.geometry.transforms import RigidTransform

#: Added to the ray's radial norm as the OmniMVS tools do, so that a ray on the optical axis does not divide by 0.
_EPS = sys.float_info.epsilon


def polyval_ascending(coeffs: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Evaluate ``sum_k coeffs[k] * x**k`` by Horner's rule (coeffs [K], x [...])."""
    out = torch.full_like(x, float(coeffs[-1]))
    for c in coeffs.flip(0)[1:].tolist():
        out.mul_(x).add_(c)
    return out


@dataclass(frozen=True)
class OcamCamera:
    """One calibrated fisheye camera of the rig.

    Attributes:
        cam_id: 1-based camera number (1 front, 2 right, 3 back, 4 left on the OmniMVS rigs).
        poly: direct polynomial coefficients, ascending powers (pixels).
        inv_poly: inverse polynomial coefficients, ascending powers of theta (rad -> pixels).
        center: distortion centre ``(row, col)`` in pixels.
        affine: ``(c, d, e)`` of the sensor's affine distortion.
        image_size: ``(height, width)`` in pixels.
        max_fov_deg: full field of view (deg) beyond which rays count as outside the camera's view.
        pose: ``[rx, ry, rz, tx, ty, tz]`` camera-to-rig (rotation vector rad, translation m).
        invalid_mask_file: file name of the out-of-FoV mask, relative to the dataset folder ('' if none).
        img_dir: image folder relative to the dataset folder.
    """

    cam_id: int
    poly: tuple[float, ...]
    inv_poly: tuple[float, ...]
    center: tuple[float, float]
    affine: tuple[float, float, float]
    image_size: tuple[int, int]
    max_fov_deg: float
    pose: tuple[float, ...]
    invalid_mask_file: str = ""
    img_dir: str = ""
    _cache: dict = field(default_factory=dict, compare=False, hash=False, repr=False)

    @property
    def height(self) -> int:
        return self.image_size[0]

    @property
    def width(self) -> int:
        return self.image_size[1]

    @property
    def max_theta(self) -> float:
        """Half the FoV (rad), measured from the optical axis."""
        return math.radians(self.max_fov_deg) / 2.0

    @property
    def cam2rig(self) -> RigidTransform:
        return RigidTransform.from_pose(self.pose)

    @property
    def rig2cam(self) -> RigidTransform:
        return self.cam2rig.inverse()

    def pixel_to_ray(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Back-project pixels to rays in the camera frame.

        Args:
            pixels: [..., 2] ``(col, row)`` pixel coordinates.

        Returns:
            rays: [..., 3] float64 unit rays (camera frame); NaN where outside the FoV.
            valid: [...] bool, True where the ray lies within ``max_fov_deg``.
        """
        p = pixels.to(torch.float64)
        c, d, e = self.affine
        u = p[..., 1] - self.center[0]  # row offset
        v = p[..., 0] - self.center[1]  # column offset
        invdet = 1.0 / (c - d * e)
        row = invdet * (u - d * v)
        col = invdet * (-e * u + c * v)
        rho = torch.sqrt(col * col + row * row)
        z = polyval_ascending(torch.tensor(self.poly, dtype=torch.float64), rho)
        theta = torch.atan2(rho, -z)  # angle from the optical axis
        rays = torch.stack((col, row, -z), dim=-1)
        rays = rays / torch.linalg.vector_norm(rays, dim=-1, keepdim=True)
        valid = theta <= self.max_theta
        rays = torch.where(valid[..., None], rays, torch.full_like(rays, float("nan")))
        return rays, valid

    def ray_to_pixel(self, points: torch.Tensor, refine: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """Project camera-frame points (or rays) to pixels.

        Args:
            points: [..., 3] points or directions in the camera frame (any scale).
            refine: polish ``inv_poly``'s radius with Newton steps on the direct polynomial, so that this is the
                exact inverse of :meth:`pixel_to_ray`. The two polynomials of a calibration are separate fits and
                disagree by up to a few pixels (about 2 px on the itbt rig, 0.005 px on the urban rig); ``False``
                is the official ``world2cam`` (``inv_poly`` alone), which the sweep grids use.

        Returns:
            pixels: [..., 2] float64 ``(col, row)``; NaN where the point lies outside the FoV.
            valid: [...] bool, True where the angle from the optical axis is at most ``max_fov_deg / 2``.
        """
        p = points.to(torch.float64)
        col, row, valid = self.project_xyz(p[..., 0], p[..., 1], p[..., 2], refine=refine)
        pixels = torch.stack((col, row), dim=-1).masked_fill_(~valid[..., None], float("nan"))
        return pixels, valid

    def project_xyz(
        self, x: torch.Tensor, y: torch.Tensor, z: torch.Tensor, refine: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`ray_to_pixel` on separate float64 coordinate tensors, without the NaN fill (the hot path).

        Returns:
            col, row: [...] pixel coordinates (meaningless where not valid).
            valid: [...] bool, inside the FoV.
        """
        norm = torch.sqrt(x * x + y * y).add_(_EPS)
        theta = torch.atan2(-z, norm)  # angle from the image plane
        valid = theta <= self.max_theta - math.pi / 2
        rho = polyval_ascending(torch.tensor(self.inv_poly, dtype=torch.float64), theta)
        if refine and len(self.poly) > 1:
            rho = self._refine_rho(rho, norm, z)
        scale = rho.div_(norm)
        row_n = y * scale
        col_n = scale.mul_(x)
        c, d, e = self.affine
        row = row_n * c + col_n * d + self.center[0]
        col = row_n.mul_(e).add_(col_n).add_(self.center[1])
        return col, row, valid

    def _refine_rho(self, rho: torch.Tensor, norm: torch.Tensor, z: torch.Tensor, steps: int = 10) -> torch.Tensor:
        """Newton's method on ``rho*cos(a) + poly(rho)*sin(a) = 0`` (a = angle from the axis), from ``rho``."""
        length = torch.sqrt(norm * norm + z * z)
        cos_a, sin_a = z / length, norm / length
        poly = torch.tensor(self.poly, dtype=torch.float64)
        dpoly = poly[1:] * torch.arange(1, len(poly), dtype=torch.float64)
        for _ in range(steps):
            g = rho * cos_a + polyval_ascending(poly, rho) * sin_a
            dg = cos_a + polyval_ascending(dpoly, rho) * sin_a
            step = g / dg
            rho = rho - step
            if rho.numel() == 0 or float(step.abs().max()) < 1e-9:  # quadratic convergence: usually 2-3 steps
                break
        return rho

    def fov_mask(self) -> torch.Tensor:
        """[H, W] bool: True where a pixel's ray lies inside the FoV (the complement of the invalid mask)."""
        if "fov" not in self._cache:
            ys, xs = torch.meshgrid(
                torch.arange(self.height, dtype=torch.float64),
                torch.arange(self.width, dtype=torch.float64),
                indexing="ij",
            )
            _, valid = self.pixel_to_ray(torch.stack((xs, ys), dim=-1))
            self._cache["fov"] = valid
        return self._cache["fov"]

    def invalid_mask(self) -> torch.Tensor:
        """[H, W] bool: True outside the FoV, as the OmniMVS tools compute it when no mask file exists."""
        return ~self.fov_mask()

    def scaled(self, factor: float) -> "OcamCamera":
        """The same lens for images resized by ``factor`` (e.g. 0.25 for 768x800 -> 192x200).

        Pixel centres map as ``x' = (x + 0.5) * factor - 0.5``; the direct polynomial keeps the ray direction
        (``a_k' = a_k * factor**(1-k)``) and the inverse one scales radii (``b_k' = b_k * factor``).
        """
        h, w = self.image_size
        poly = tuple(a * factor ** (1 - k) for k, a in enumerate(self.poly))
        inv_poly = tuple(b * factor for b in self.inv_poly)
        center = tuple((c + 0.5) * factor - 0.5 for c in self.center)
        return replace(
            self,
            poly=poly,
            inv_poly=inv_poly,
            center=center,  # type: ignore[arg-type]
            image_size=(int(round(h * factor)), int(round(w * factor))),
            _cache={},
        )

    def to_config(self) -> dict:
        """The camera's entry of an OmniMVS ``config.yaml`` (``cameras[i]``)."""
        return {
            "cam_id": self.cam_id,
            "img_dir": self.img_dir or f"cam{self.cam_id}",
            "model": "ocam",
            "poly": [len(self.poly), *[float(a) for a in self.poly]],
            "inv_poly": [len(self.inv_poly), *[float(b) for b in self.inv_poly]],
            "center": [float(c) for c in self.center],
            "affine": [float(a) for a in self.affine],
            "image_size": [int(s) for s in self.image_size],
            "invalid_mask": self.invalid_mask_file or f"mask{self.cam_id}.png",
            "pose": [float(x) for x in self.pose],
            "max_fov": float(self.max_fov_deg),
        }
