"""Correlation volume pyramid along the sweep-depth axis and its lookup (paper Eq. 4, Sec. III-C)."""

from __future__ import annotations

import math

import torch
from torch import Tensor


class CorrPyramid:
    """All-depth correlation of the reference and target volumes, pooled into a pyramid.

    C = <S_ref, S_tgt> / sqrt(C) over channels -> [B, h, w, n]; level l (l = 0..levels-1) average-pools
    the depth axis by 2^l (a trailing odd plane is dropped, as ``avg_pool`` does).

    Args:
        reference: [B, C, h, w, n] reference volume (float).
        target: [B, C, h, w, n] target volume (float).
        num_levels: pyramid levels (4 in the paper).
        radius: lookup radius r; each level gives 2r+1 samples.
    """

    def __init__(self, reference: Tensor, target: Tensor, num_levels: int = 4, radius: int = 4) -> None:
        if reference.shape != target.shape:
            raise ValueError(f"reference {tuple(reference.shape)} and target {tuple(target.shape)} differ")
        self.num_levels = num_levels
        self.radius = radius
        channels = reference.shape[1]
        corr = torch.einsum("bchwn,bchwn->bhwn", reference, target) / math.sqrt(channels)
        self.pyramid: list[Tensor] = [corr]
        for _ in range(1, num_levels):
            n = corr.shape[-1] // 2
            corr = corr[..., : 2 * n].unflatten(-1, (n, 2)).mean(-1)
            self.pyramid.append(corr)

    @property
    def out_channels(self) -> int:
        """Channels of a lookup result: levels * (2r + 1)."""
        return self.num_levels * (2 * self.radius + 1)

    def __call__(self, index: Tensor) -> Tensor:
        """Sample every level around the current estimate.

        Args:
            index: [B, 1, h, w] fractional inverse-depth index in half-sweep units (level-0 planes).

        Returns:
            [B, levels*(2r+1), h, w]: channel l*(2r+1) + k holds level l at index/2^l + (k - r),
            linearly interpolated along depth, with zeros outside [0, n_l - 1] (the same values as
            ``grid_sample`` with ``align_corners=True`` and zero padding in the official code).
        """
        r = self.radius
        # A NaN estimate (diverged training) reads zeros instead of an out-of-range gather; the loss check names it.
        pos = torch.nan_to_num(index[:, 0, :, :, None], nan=-1e4, posinf=1e4, neginf=-1e4)  # [B, h, w, 1]
        offsets = torch.arange(-r, r + 2, device=index.device, dtype=index.dtype)  # 2r+2 integer taps
        samples = []
        for level, corr in enumerate(self.pyramid):
            x = pos / 2**level
            x0 = torch.floor(x)
            frac = (x - x0).to(corr.dtype)
            taps = x0 + offsets  # [B, h, w, 2r+2]
            inside = (taps >= 0) & (taps <= corr.shape[-1] - 1)
            taps_idx = taps.clamp(0, corr.shape[-1] - 1).long()
            vals = torch.gather(corr, -1, taps_idx) * inside.to(corr.dtype)
            # Sample k lies between taps k and k+1 with the same fractional part for every k.
            samples.append(vals[..., :-1] * (1 - frac) + vals[..., 1:] * frac)
        return torch.cat(samples, dim=-1).permute(0, 3, 1, 2).contiguous()
