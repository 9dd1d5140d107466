"""Spherical sweeping: warp the four fisheye feature maps onto the sweep spheres (paper Eq. 2)."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor

NUM_CAMERAS = 4


def spherical_sweep(features: Tensor, grids: Tensor) -> list[Tensor]:
    """Bilinearly sample each camera's feature map at its sweep grid.

    The official code samples with a 5-D trilinear ``grid_sample`` over a dummy unit axis; with
    ``align_corners=True`` the dummy coordinate 0 falls exactly on the only sample, so that is the same
    as this 2-D bilinear ``grid_sample`` (zero padding, ``align_corners=True``), which is cheaper.

    Args:
        features: fisheye feature maps [B, 4, C, Hf, Wf] (cameras in the order front, right, back,
            left = cam1..cam4), or [B*4, C, Hf, Wf] with the camera as the fast index (b*4 + cam).
        grids: float sweep grids [4, h, w, n, 2] in the same camera order: normalised image
            coordinates as ``F.grid_sample`` expects with ``align_corners=True`` (x = column, y = row,
            -1..1 across the full fisheye image), clipped to [-2, 1]; -2 marks points outside a
            camera's field of view (sampled as zeros).

    Returns:
        Four spherical feature volumes, each [B, C, h, w, n] (float, same dtype as ``features``),
        zero where the sphere point is not seen by that camera.
    """
    if features.dim() == 4:
        features = features.view(-1, NUM_CAMERAS, *features.shape[1:])
    if features.dim() != 5 or features.shape[1] != NUM_CAMERAS:
        raise ValueError(f"features must be [B, 4, C, Hf, Wf], got {tuple(features.shape)}")
    if grids.dim() != 5 or grids.shape[0] != NUM_CAMERAS or grids.shape[-1] != 2:
        raise ValueError(f"grids must be [4, h, w, n, 2], got {tuple(grids.shape)}")
    b, cams, c, hf, wf = features.shape
    _, h, w, n, _ = grids.shape
    # One call for all cameras: cameras become grid_sample's batch, (batch x channels) its channels,
    # so the grid is shared over the batch without being repeated.
    feats = features.transpose(0, 1).reshape(cams, b * c, hf, wf)
    flat_grid = grids.to(feats.dtype).reshape(cams, h, w * n, 2)
    sampled = F.grid_sample(feats, flat_grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    volumes = sampled.view(cams, b, c, h, w, n)
    return [volumes[i] for i in range(cams)]
