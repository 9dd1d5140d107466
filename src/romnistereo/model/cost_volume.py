"""The cost volume: spherical sweep -> volume generator -> all-depth correlation (paper Sec. III-B, Eq. 2-4)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from romnistereo.model.corr import CorrPyramid, correlation
from romnistereo.model.generators import VolumeGenerator
from romnistereo.model.sweep import spherical_sweep


class CostVolume(nn.Module):
    """Warps the four cameras' features onto the sweep spheres, combines them into the reference and target volumes
    with the model's volume generator, and correlates the two along depth. No parameters of its own (the generator
    is the model's ``volume_gen``, passed in, so that its parameters keep their official state_dict keys).

    The sweep and the correlation run in float32 whatever autocast the caller chose; the generator runs under it.

    Args:
        corr_levels: levels of the correlation pyramid (:meth:`pyramid`).
        corr_radius: lookup radius of the pyramid.
    """

    def __init__(self, corr_levels: int = 4, corr_radius: int = 4) -> None:
        super().__init__()
        self.corr_levels = corr_levels
        self.corr_radius = corr_radius

    def forward(self, features: Tensor, grids: Tensor, generator: VolumeGenerator) -> tuple[Tensor, Tensor]:
        """Args:
            features: fisheye feature maps [B, 4, C, Hf, Wf] (front, right, back, left).
            grids: sweep grids [4, h, w, n, 2] (see :func:`spherical_sweep`).
            generator: the volume generator.

        Returns:
            (reference volume [B, C, h, w, n] float32, the context volume too; correlation
            <reference, target> / sqrt(C) [B, h, w, n] float32).
        """
        device = features.device.type
        with torch.autocast(device, enabled=False):
            volumes = spherical_sweep(features.float(), grids)
        reference, target = generator(volumes, grids)
        reference, target = reference.float(), target.float()
        with torch.autocast(device, enabled=False):
            return reference, correlation(reference, target)

    def pyramid(self, corr: Tensor) -> CorrPyramid:
        """The correlation pyramid of ``corr`` [B, h, w, n] that the recurrent lookups read."""
        return CorrPyramid.from_correlation(corr, num_levels=self.corr_levels, radius=self.corr_radius)
