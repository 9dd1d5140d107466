"""Correlation volume pyramid along the sweep-depth axis and its lookup (paper Eq. 4, Sec. III-C)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from romnistereo.accel import native
from romnistereo.accel.gradbank import GradientBank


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


def _lookup_backward(buffer: Tensor, grad: Tensor, pos: Tensor, consts: tuple[Tensor, Tensor, Tensor, Tensor]) -> None:
    # The taps are recomputed from the estimate: keeping them was 9.4 MB per iteration at paper size (int64 taps
    # and their fractions), 113 MB of a training step's peak over 12 iterations, for ~1 ms of recomputation each.
    taps, frac = _taps(pos, consts)
    # Each tap's gradient from the two samples beside it, then one scatter (the lerp of overlapping slices would
    # zero-fill a full tap tensor per slice and add them).
    weight = frac.to(grad.dtype)[..., None]
    g = grad.new_empty(taps.shape)
    torch.mul(grad, 1 - weight, out=g[..., :-1])
    g[..., -1:].zero_()
    g[..., 1:].addcmul_(grad, weight)
    buffer.scatter_add_(-1, taps.flatten(-2), g.flatten(-2))


def _lookup_native(flat: Tensor, pos: Tensor, kernels: native.CorrKernels, tables: tuple[Tensor, Tensor],
                   radius: int) -> Tensor:
    """:func:`_lookup` by the C kernel, written channel-major: flat [B, h, w, P] contiguous float32, pos [B, h, w]
    -> [B, L * (2r + 1), h, w]."""
    b, h, w, p = flat.shape
    first, size = tables
    levels = first.numel()
    out = flat.new_empty(b, levels * (2 * radius + 1), h, w)
    pos = pos.contiguous()

    def part(k: int, n: int) -> None:
        kernels.lookup(flat.data_ptr(), pos.data_ptr(), b, h * w, p, levels, first.data_ptr(), size.data_ptr(),
                       radius, *native.share(b * h * w, k, n), out.data_ptr())

    native.run_parts(part, b * h * w)
    return out


def _lookup_native_backward(buffer: Tensor, grad: Tensor, pos: Tensor, kernels: native.CorrKernels,
                            tables: tuple[Tensor, Tensor], radius: int) -> None:
    """:func:`_lookup_backward` by the C kernel: adds the gradient of grad [B, L * (2r + 1), h, w] into buffer
    [B, h, w, P] (contiguous); every pixel's row is its own, so the threads' pixel ranges never collide."""
    b, h, w, p = buffer.shape
    first, size = tables
    grad, pos = grad.contiguous(), pos.contiguous()

    def part(k: int, n: int) -> None:
        kernels.lookup_backward(grad.data_ptr(), pos.data_ptr(), b, h * w, p, first.numel(), first.data_ptr(),
                                size.data_ptr(), radius, *native.share(b * h * w, k, n), buffer.data_ptr())

    native.run_parts(part, b * h * w)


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
        channels = reference.shape[1]
        corr = torch.einsum("bchwn,bchwn->bhwn", reference, target) / math.sqrt(channels)
        self._build(corr, num_levels, radius)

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
        # Training: the 12 lookups' gradients go into one buffer (see romnistereo.accel.gradbank).
        self._bank = GradientBank(self.flat)
        self._starts = starts
        self._tables = (torch.tensor(starts), torch.tensor(self.sizes))  # int64, for the C lookup
        self._constants: dict[tuple[torch.device, torch.dtype], tuple[Tensor, Tensor, Tensor, Tensor]] = {}

    def _consts(self, device: torch.device, dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        key = (device, dtype)
        if key not in self._constants:
            self._constants[key] = (
                torch.tensor([0.5**lvl for lvl in range(self.num_levels)], device=device, dtype=dtype),
                torch.tensor(self._starts, device=device, dtype=dtype)[:, None],
                torch.tensor(self.sizes, device=device, dtype=dtype)[:, None],
                torch.arange(-self.radius, self.radius + 2, device=device, dtype=dtype),
            )
        return self._constants[key]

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
        kernels = self._native_kernels(pos)
        if kernels is not None:
            return self._bank.read(_lookup_native, _lookup_native_backward, pos, kernels, self._tables, self.radius)
        out = self._bank.read(_lookup, _lookup_backward, pos, self._consts(pos.device, pos.dtype))
        return out.view(b, h, w, -1).permute(0, 3, 1, 2).contiguous()

    def _native_kernels(self, pos: Tensor) -> native.CorrKernels | None:
        """The C lookup where it applies: float32 on the CPU, a contiguous pyramid."""
        flat = self.flat
        if flat.device.type != "cpu" or flat.dtype != torch.float32 or pos.dtype != torch.float32:
            return None
        if not flat.is_contiguous():
            return None
        return native.corr_kernels()
