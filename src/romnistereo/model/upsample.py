"""Convex upsampling of the inverse-depth index field (RAFT), as the official ``upsample_invdepth_idx``."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def convex_upsample(index: Tensor, mask: Tensor, factor: int, circular_seam: bool = False) -> Tensor:
    """Upsample by a learned convex combination of each pixel's 3x3 neighbourhood.

    Args:
        index: [B, 1, h, w] inverse-depth index in half-sweep units (1/factor of the output units).
        mask: [B, 9*factor*factor, h, w] logits, laid out as (9 neighbours, factor rows, factor cols);
            a softmax over the 9 neighbours makes the weights convex.
        factor: upsampling factor 2^num_downsample; the values are multiplied by it so the output is in
            units of the full N-sample sweep.
        circular_seam: wrap the panorama's left/right seam instead of zero padding (off = official).

    Returns:
        [B, 1, factor*h, factor*w] inverse-depth index in full-sweep units.
    """
    b, ch, h, w = index.shape
    mask = torch.softmax(mask.view(b, 1, 9, factor, factor, h, w), dim=2)
    scaled = factor * index
    if circular_seam:
        scaled = F.pad(F.pad(scaled, (1, 1, 0, 0), mode="circular"), (0, 0, 1, 1))
        patches = F.unfold(scaled, [3, 3])
    else:
        patches = F.unfold(scaled, [3, 3], padding=1)
    patches = patches.view(b, ch, 9, 1, 1, h, w)
    up = torch.sum(mask * patches, dim=2)  # [B, ch, factor, factor, h, w]
    up = up.permute(0, 1, 4, 2, 5, 3)  # [B, ch, h, factor, w, factor]
    return up.reshape(b, ch, factor * h, factor * w)
