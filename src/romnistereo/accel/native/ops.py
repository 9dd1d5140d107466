"""Python entry points of the C kernels used by the accelerated components.

Each function takes tensors (never raw pointers) and returns tensors or fills the output tensors it is given.
"""

from __future__ import annotations

import torch
from torch import Tensor

from romnistereo.accel.native.build import corr_kernels, run_parts, share, volume_kernels


def corr_available() -> bool:
    """Whether the correlation lookup kernels can run here (built, loaded)."""
    return corr_kernels() is not None


def corr_lookup(flat: Tensor, pos: Tensor, first: Tensor, size: Tensor, radius: int) -> Tensor:
    """Sample the correlation pyramid: flat [B, h, w, P] float32, pos [B, h, w] float32 (level-0 planes),
    first / size [L] int64 (each level's first real plane in P, its plane count) -> [B, L * (2r + 1), h, w]."""
    kernels = corr_kernels()
    b, h, w, p = flat.shape
    levels = first.numel()
    out = flat.new_empty(b, levels * (2 * radius + 1), h, w)
    pos = pos.contiguous()

    def part(k: int, n: int) -> None:
        kernels.lookup(flat.data_ptr(), pos.data_ptr(), b, h * w, p, levels, first.data_ptr(), size.data_ptr(),
                       radius, *share(b * h * w, k, n), out.data_ptr())

    run_parts(part, b * h * w)
    return out


def corr_lookup_backward_(buffer: Tensor, grad: Tensor, pos: Tensor, first: Tensor, size: Tensor,
                          radius: int) -> None:
    """Add the gradient of :func:`corr_lookup` for grad [B, L * (2r + 1), h, w] into buffer [B, h, w, P] in place;
    every pixel's row is its own, so the threads' pixel ranges never collide."""
    kernels = corr_kernels()
    b, h, w, p = buffer.shape
    grad, pos = grad.contiguous(), pos.contiguous()

    def part(k: int, n: int) -> None:
        kernels.lookup_backward(grad.data_ptr(), pos.data_ptr(), b, h * w, p, first.numel(), first.data_ptr(),
                                size.data_ptr(), radius, *share(b * h * w, k, n), buffer.data_ptr())

    run_parts(part, b * h * w)


def blend_available(channels: int) -> bool:
    """Whether the fused blend backward can run here for ``channels`` channels."""
    kernels = volume_kernels()
    return kernels is not None and channels <= kernels.max_channels


def blend_backward(g_ref: Tensor | None, g_corr: Tensor | None, other: Tensor, diff: Tensor, hidden: Tensor,
                   weight: Tensor, w2: Tensor, inv: float, second: bool, g_vol: Tensor,
                   g_hid: Tensor | None) -> Tensor:
    """One opposite-adaptive blend's backward over all points (``volumes.c``), all float32 contiguous: g_ref
    [points, C] or None, g_corr [points] or None, the other blend's output [points, C], diff [points, C], hidden
    [points, C], weight [points], w2 [C]; inv = 1 / sqrt(C). Writes g_vol (G w, or G (1 - w) with ``second``) and
    g_hid [points, C]; returns the float64 sums [2C + 1] (b1's, w2's and b2's gradients; zeros with ``second``)."""
    kernels = volume_kernels()
    points, c = other.shape

    def ptr(t: Tensor | None) -> int | None:
        return None if t is None else t.data_ptr()

    def part(k: int, n: int) -> Tensor:
        sums = torch.zeros(2 * c + 1, dtype=torch.float64)  # this part's own partial sums
        kernels.blend_backward(ptr(g_ref), ptr(g_corr), other.data_ptr(), diff.data_ptr(), hidden.data_ptr(),
                               weight.data_ptr(), w2.data_ptr(), c, inv, *share(points, k, n), int(second),
                               g_vol.data_ptr(), ptr(g_hid), sums.data_ptr())
        return sums

    return torch.stack(run_parts(part, points)).sum(0)
