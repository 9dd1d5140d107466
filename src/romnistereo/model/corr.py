"""Correlation volume pyramid along the sweep-depth axis and its lookup (paper Eq. 4, Sec. III-C)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor


def _taps(pos: Tensor, consts: tuple[Tensor, Tensor, Tensor, Tensor]) -> tuple[Tensor, Tensor]:
    """pos [B, h, w] (level-0 planes) -> (taps [B, h, w, L, T] long: the T = 2r+2 integer taps of every level, as
    indices into the pyramid's flat tensor; frac [B, h, w, L]: the fractional position, the same for every tap)."""
    scale, first, upper, offsets = consts
    x = pos[..., None] * scale  # [B, h, w, L]; exact: powers of two
    x0 = torch.floor(x)
    # Integer taps x0-r .. x0+r+1 of every level; -1 and n_l are that level's zero planes, beyond is clamped there.
    tap = torch.clamp(x0[..., None] + offsets, min=-1)
    tap = torch.minimum(tap, upper).add_(first)
    return tap.long(), x - x0


def _lookup(flat: Tensor, pos: Tensor, consts: tuple[Tensor, Tensor, Tensor, Tensor]) -> Tensor:
    """flat [B, h, w, P], pos [B, h, w] -> [B, h, w, L, T-1]: sample k lies between taps k and k+1 (see
    :func:`_taps`)."""
    taps, frac = _taps(pos, consts)
    vals = torch.gather(flat, -1, taps.flatten(-2)).view(taps.shape)
    return torch.lerp(vals[..., :-1], vals[..., 1:], frac.to(flat.dtype)[..., None])


def correlation(reference: Tensor, target: Tensor) -> Tensor:
    """The all-depth correlation <S_ref, S_tgt> / sqrt(C) over channels: [B, C, h, w, n] x 2 -> [B, h, w, n]."""
    return torch.einsum("bchwn,bchwn->bhwn", reference, target) / math.sqrt(reference.shape[1])


class CorrPyramid:
    """All-depth correlation of the reference and target volumes, pooled into a pyramid.

    C = <S_ref, S_tgt> / sqrt(C) over channels -> [B, h, w, n]; level l (l = 0..levels-1) average-pools
    the depth axis by 2^l (a trailing odd plane is dropped, as ``avg_pool`` does).

    All levels live in one tensor [B, h, w, sum_l (n_l + 2)], each level framed by a zero plane on either side,
    so that one ``gather`` per iteration reads every level's taps and out-of-range taps read those zeros (no
    masks). ``pyramid`` holds the levels as views into it.

    Args:
        reference: [B, C, h, w, n] reference volume (float).
        target: [B, C, h, w, n] target volume (float).
        num_levels: pyramid levels (4 in the paper).
        radius: lookup radius r; each level gives 2r+1 samples.
    """

    def __init__(self, reference: Tensor, target: Tensor, num_levels: int = 4, radius: int = 4) -> None:
        if reference.shape != target.shape:
            raise ValueError(f"reference {tuple(reference.shape)} and target {tuple(target.shape)} differ")
        self._build(correlation(reference, target), num_levels, radius)

    @classmethod
    def from_correlation(cls, corr: Tensor, num_levels: int = 4, radius: int = 4) -> CorrPyramid:
        """The pyramid of an already computed (normalised) correlation volume [B, h, w, n]."""
        pyramid = cls.__new__(cls)
        pyramid._build(corr, num_levels, radius)
        return pyramid

    def _build(self, corr: Tensor, num_levels: int, radius: int) -> None:
        if num_levels < 1:
            raise ValueError(f"num_levels must be >= 1, got {num_levels}")
        self.num_levels = num_levels
        self.radius = radius
        levels = [corr]
        for _ in range(1, num_levels):
            n = corr.shape[-1] // 2
            corr = corr[..., : 2 * n].unflatten(-1, (n, 2)).mean(-1)
            levels.append(corr)
        self.sizes = [level.shape[-1] for level in levels]
        self.flat = torch.cat([F.pad(level, (1, 1)) for level in levels], dim=-1)
        starts, start = [], 0
        for size in self.sizes:
            starts.append(start + 1)  # first real plane of the level (after its leading zero plane)
            start += size + 2
        self.pyramid: list[Tensor] = [self.flat[..., s : s + n] for s, n in zip(starts, self.sizes)]
        self._starts = starts
        self._consts = self._constants(corr.device, corr.dtype)

    def _constants(self, device: torch.device, dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(scale [L]: 2^-l; first [L, 1]: each level's first plane in ``flat``; size [L, 1]: its planes; offsets
        [2r + 2]: -r .. r + 1), made on the device from integers (no host-to-device copy, so no synchronisation)."""
        levels = torch.arange(self.num_levels, device=device)
        sizes = torch.full_like(levels, self.sizes[0]).div(2**levels, rounding_mode="floor")
        starts = torch.cumsum(sizes + 2, 0) - sizes - 1
        return (torch.pow(0.5, levels).to(dtype), starts.to(dtype)[:, None], sizes.to(dtype)[:, None],
                torch.arange(-self.radius, self.radius + 2, device=device, dtype=dtype))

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
        b, _, h, w = index.shape
        # A NaN estimate (diverged training) reads zeros instead of an out-of-range gather; the loss check names it.
        pos = torch.nan_to_num(index[:, 0], nan=-1e4, posinf=1e4, neginf=-1e4)  # [B, h, w]
        out = _lookup(self.flat, pos, self._consts)
        return out.view(b, h, w, -1).permute(0, 3, 1, 2).contiguous()
