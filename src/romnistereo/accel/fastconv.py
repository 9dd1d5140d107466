"""Faster convolutions for the update block on CPU, with exact fallbacks.

Why. With batch size 1 PyTorch routes every CPU conv to oneDNN's direct algorithm (it only picks NNPACK from
batch 16 on). The update block's 3x3 convs (128->127, 64->64, ...) at 1/2 resolution are ~95 % of the model's
arithmetic; NNPACK's Winograd F(6x6, 3x3) kernels run them several times faster than oneDNN's direct ones, and the
residual head's single-output 3x3 conv, which oneDNN runs far below its normal rate, is several times faster as a
1x1 conv to its 9 taps plus a shifted sum (BENCHMARKS.md, "Kernel measurements"). Both change the rounding only
(Winograd: relative error ~1e-5 of the output's scale); test-mode predictions stay within the model's tolerance
against the official code.

What. :func:`conv2d` is ``F.conv2d`` (stride 1, no dilation, one group) taking those paths, and one more for the
backward pass (convs of one input channel get an im2col weight gradient, :class:`_SingleInputConv`), where it
can: CPU, float32, no autocast to a lower precision, at least :data:`MIN_PIXELS` output pixels; Winograd also
needs a 3x3 kernel, at least :data:`MIN_OUT_CHANNELS` outputs and NNPACK (:func:`winograd_enabled`). Anything
else, or an NNPACK error (then NNPACK is off for the process, with a warning), is ``F.conv2d``. Whether a model
calls this module at all is decided once, by :func:`romnistereo.accel.accelerate`. Gradients: the input gradient
is again a Winograd conv (of the output gradient with the flipped, transposed kernel); the weight gradient of a
conv with at least :data:`WINOGRAD_WGRAD_MIN_CHANNELS` inputs and outputs is a Winograd F(3x3, 6x6) product
(:func:`winograd_weight_grad`, faster than oneDNN's there; its tile transforms are the operator
``romni::winograd_tiles`` of :mod:`romnistereo.accel.native` where it builds, else torch ops), other weight
gradients and the bias gradient come from PyTorch's ``convolution_backward``. The backward of a 1x1 conv is two
matrix products (:class:`_PointwiseConv`); a conv of one input channel (any stride) gets an im2col weight gradient.

NNPACK is reached through torch's private bindings (``torch._nnpack_available``,
``torch._nnpack_spatial_convolution``), used only here and only for the torch versions in
:data:`NNPACK_TORCH_VERSIONS`; outside them :func:`winograd_enabled` is False (one warning) and the convs take
the reference path.
"""

from __future__ import annotations

import functools
import re
import threading
import warnings
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from romnistereo.accel import native

#: The torch versions [first, end) whose private NNPACK bindings this module was tested with.
NNPACK_TORCH_VERSIONS = ((2, 4), (2, 14))

_state: dict[str, bool | None] = {"ready": None}
_lock = threading.Lock()


def _torch_version(version: str) -> tuple[int, int]:
    """(major, minor) of a torch version string ("2.13.0+cpu" -> (2, 13)); (0, 0) where it does not parse."""
    match = re.match(r"(\d+)\.(\d+)", version)
    return (int(match[1]), int(match[2])) if match else (0, 0)


def _nnpack_ready() -> bool:
    first, end = NNPACK_TORCH_VERSIONS
    if not first <= _torch_version(str(torch.__version__)) < end:
        warnings.warn(f"torch {torch.__version__} is outside the versions whose private NNPACK API romnistereo was "
                      f"tested with (>= {first[0]}.{first[1]}, < {end[0]}.{end[1]}): no Winograd convs, using the "
                      "reference path", RuntimeWarning, stacklevel=4)
        return False
    try:
        # _nnpack_available() also initialises NNPACK; without it every NNPACK call fails.
        return bool(torch._nnpack_available())
    except Exception:  # noqa: BLE001 - a build without the op
        return False


def winograd_enabled() -> bool:
    """Whether :func:`conv2d` may use NNPACK's Winograd convs: a tested torch version, NNPACK compiled in and
    initialised, and no NNPACK error so far in this process (decided on the first call)."""
    if _state["ready"] is None:
        with _lock:
            if _state["ready"] is None:
                _state["ready"] = _nnpack_ready()
    return bool(_state["ready"])


def _disable(err: Exception) -> None:
    if _state["ready"]:
        warnings.warn(f"NNPACK convolution failed ({err}); using torch's default convolution from now on",
                      RuntimeWarning, stacklevel=3)
    _state["ready"] = False


#: Feature maps with fewer pixels (batch x h x w) stay on torch's default path: the absolute gain there is below
#: a millisecond per conv, and small inputs (unit tests, comparisons) keep oneDNN's rounding.
MIN_PIXELS = 2048
#: Convs with fewer output channels stay on the default path: NNPACK gains nothing there, while from 24 outputs on
#: it does, C = 4's fused GRU gates (140 -> 24) included (BENCHMARKS.md, "Kernel measurements").
MIN_OUT_CHANNELS = 24


#: Weight gradients of convs with at least this many input and output channels are Winograd products: from here on
#: they match or beat oneDNN's, while below it the transforms of the wide side outweigh the small product
#: (BENCHMARKS.md, "Kernel measurements").
WINOGRAD_WGRAD_MIN_CHANNELS = 24


@functools.lru_cache(maxsize=8)
def _winograd_transforms(dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
    """The F(6x6, 3x3) transforms (interpolation points 0, +-1, +-2, +-1/2, infinity): A [8, 6] (a 6x6
    output-gradient tile to 8x8: A dY A^T), B^T [8, 8] (an 8x8 input tile: B^T X B), and G^T (x) G^T [9, 64] (back to
    the 3x3 kernel, as one 2-D product)."""
    bt = torch.tensor([
        [1, 0, -21 / 4, 0, 21 / 4, 0, -1, 0],
        [0, 1, 1, -17 / 4, -17 / 4, 1, 1, 0],
        [0, -1, 1, 17 / 4, -17 / 4, -1, 1, 0],
        [0, 1 / 2, 1 / 4, -5 / 2, -5 / 4, 2, 1, 0],
        [0, -1 / 2, 1 / 4, 5 / 2, -5 / 4, -2, 1, 0],
        [0, 2, 4, -5 / 2, -5, 1 / 2, 1, 0],
        [0, -2, 4, 5 / 2, -5, -1 / 2, 1, 0],
        [0, -1, 0, 21 / 4, 0, -21 / 4, 0, 1],
    ], dtype=torch.float64)
    g = torch.tensor([
        [1, 0, 0], [-2 / 9, -2 / 9, -2 / 9], [-2 / 9, 2 / 9, -2 / 9], [1 / 90, 1 / 45, 2 / 45],
        [1 / 90, -1 / 45, 2 / 45], [32 / 45, 16 / 45, 8 / 45], [32 / 45, -16 / 45, 8 / 45], [0, 0, 1],
    ], dtype=torch.float64)
    a = torch.tensor([
        [1, 1, 1, 1, 1, 1, 1, 0], [0, 1, -1, 2, -2, 1 / 2, -1 / 2, 0], [0, 1, 1, 4, 4, 1 / 4, 1 / 4, 0],
        [0, 1, -1, 8, -8, 1 / 8, -1 / 8, 0], [0, 1, 1, 16, 16, 1 / 16, 1 / 16, 0],
        [0, 1, -1, 32, -32, 1 / 32, -1 / 32, 1],
    ], dtype=torch.float64).t()
    kg = torch.einsum("ku,lv->uvkl", g, g).reshape(9, 64)
    return tuple(t.to(dtype=dtype, device=device).contiguous() for t in (a, bt, kg))  # type: ignore[return-value]


def _transform_tiles(m: Tensor, tiles: Tensor) -> Tensor:
    """M X M^T for every tile: m [8, k], tiles [C, k, k, T] (T tiles) -> [C, 64, T] (transform point i*8 + j). As
    two passes of 8 x k products (one per tile axis), 4x fewer multiplications than one 64 x k^2 product."""
    c, k, _, t = tiles.shape
    rows = torch.matmul(m, tiles.view(c, k, k * t))  # [C, 8, k*T]: the first tile axis transformed
    return torch.matmul(m, rows.view(c * 8, k, t)).view(c, 64, t)


#: Rows of 6x6 output tiles per chunk of :func:`winograd_weight_grad` (paper size: 14 rows, 4 chunks): the tiles'
#: transforms then stay a few MB instead of whole-map temporaries, and the step gets a little faster
#: (BENCHMARKS.md, "Kernel measurements").
WINOGRAD_WGRAD_TILE_ROWS = 4


def _fill_rows(slab: Tensor, src: Tensor, first: int, count: int, left: int) -> None:
    """Rows ``first .. first + count`` of ``src`` [B, C, H, W] into the leading rows of ``slab`` [B, C, R, W'],
    columns from ``left``: rows outside ``src`` become zeros (the columns outside it are zero from the slab's
    allocation, as every call writes the same columns)."""
    h, w = src.shape[-2:]
    lo, hi = max(first, 0), min(first + count, h)
    if lo > first:
        slab[:, :, : lo - first].zero_()
    if hi > lo:
        slab[:, :, lo - first : hi - first, left : left + w].copy_(src[:, :, lo:hi])
    end = max(hi - first, 0)
    if end < count:
        slab[:, :, end:count].zero_()


def winograd_weight_grad(x: Tensor, grad: Tensor, padding: tuple[int, int]) -> Tensor:
    """The weight gradient of a 3x3, stride-1 conv: x [B, I, H, W] (its input), grad [B, O, Ho, Wo] (the gradient of
    its output, padding (ph, pw)) -> [O, I, 3, 3].

    Differentiating the F(6x6, 3x3) Winograd conv gives dW = G^T [sum over 6x6 tiles of (A dY A^T) * (B^T X B)] G
    (X: the 8x8 input tile under a 6x6 output tile): the tile transforms are separable products, the sum over
    tiles is a batched product per transform point (64 GEMMs [O, tiles] x [tiles, I], accumulated over chunks of
    :data:`WINOGRAD_WGRAD_TILE_ROWS` tile rows): ~5x fewer multiplications than the direct sum. The transforms are
    the operator ``romni::winograd_tiles`` where it builds (float32 CPU), else torch ops. Rounding: relative error
    ~1e-5 of the gradient's scale (fp32)."""
    o, i = grad.shape[1], x.shape[1]
    a, bt, kg = _winograd_transforms(x.dtype, x.device)
    m = x.new_zeros(64, o, i)
    if (x.device.type == "cpu" and x.dtype == torch.float32 and grad.device.type == "cpu"
            and grad.dtype == torch.float32 and native.winograd_available()):
        _tile_products_native(x.contiguous(), grad.contiguous(), padding, m)
    else:
        _tile_products_torch(x, grad, padding, a, bt, m)
    return torch.mm(kg, m.view(64, o * i)).view(3, 3, o, i).permute(2, 3, 0, 1).contiguous()


def _tile_products_native(x: Tensor, grad: Tensor, padding: tuple[int, int], m: Tensor) -> None:
    """Adds sum over tiles of (A dY A^T) * (B^T X B) into m [64, O, I], the transforms by the operator
    ``romni::winograd_tiles`` (it splits the channels over torch's intra-op thread count); x [B, I, H, W], grad
    [B, O, Ho, Wo] contiguous float32 CPU."""
    b, i = x.shape[:2]
    o, ho, wo = grad.shape[1:]
    ty, tx = -(-ho // 6), -(-wo // 6)
    rows_max = min(WINOGRAD_WGRAD_TILE_ROWS, ty)
    # One pair of buffers for all chunks: fresh ones per chunk cost page faults.
    ubuf = x.new_empty(64 * o * b * rows_max * tx)
    vbuf = x.new_empty(64 * i * b * rows_max * tx)
    for y0 in range(0, ty, WINOGRAD_WGRAD_TILE_ROWS):
        rows = min(WINOGRAD_WGRAD_TILE_ROWS, ty - y0)
        tiles = b * rows * tx
        u, v = ubuf[: 64 * o * tiles].view(64, o, tiles), vbuf[: 64 * i * tiles].view(64, i, tiles)
        native.winograd_tiles_(x, grad, padding, y0, rows, u, v)
        m.baddbmm_(u, v.transpose(1, 2))


def _tile_products_torch(x: Tensor, grad: Tensor, padding: tuple[int, int], a: Tensor, bt: Tensor,
                         m: Tensor) -> None:
    """:func:`_tile_products_native` in torch ops (any device and dtype)."""
    b, i, h, w = x.shape
    o, ho, wo = grad.shape[1:]
    ph, pw = padding
    ty, tx = -(-ho // 6), -(-wo // 6)
    # The tiles are read from two slabs holding one chunk's rows each: the output gradient's, zero past its edges,
    # and the input's with the conv's padding. Padded copies of the whole maps (14 MB each at 128 channels and
    # 80x320) would be fresh memory on every call, and zero-filling them, mostly page faults, is a visible part of
    # a training step (BENCHMARKS.md, "Kernel measurements").
    rows_max = min(WINOGRAD_WGRAD_TILE_ROWS, ty)
    gs = grad.new_zeros(b, o, 6 * rows_max, 6 * tx)
    xs = x.new_zeros(b, i, 6 * rows_max + 2, 6 * tx + 2)
    sg, sx = gs.stride(), xs.stride()
    for y0 in range(0, ty, WINOGRAD_WGRAD_TILE_ROWS):
        rows = min(WINOGRAD_WGRAD_TILE_ROWS, ty - y0)
        tiles = b * rows * tx
        _fill_rows(gs, grad, 6 * y0, 6 * rows, 0)
        _fill_rows(xs, x, 6 * y0 - ph, 6 * rows + 2, pw)
        # Output-gradient tiles [O, 6, 6, tiles] -> [O, 64, tiles]; overlapping 8x8 input tiles at stride 6
        # [I, 8, 8, tiles] -> [I, 64, tiles].
        g = gs.as_strided((o, 6, 6, b, rows, tx), (sg[1], sg[2], sg[3], sg[0], 6 * sg[2], 6 * sg[3]))
        u = _transform_tiles(a, g.reshape(o, 6, 6, tiles).contiguous())
        cols = xs.as_strided((i, 8, 8, b, rows, tx), (sx[1], sx[2], sx[3], sx[0], 6 * sx[2], 6 * sx[3]))
        v = _transform_tiles(bt, cols.reshape(i, 8, 8, tiles).contiguous())
        m.baddbmm_(u.permute(1, 0, 2), v.permute(1, 2, 0))  # [64, O, I]


def cpu_float32_allowed(x: Tensor, weight: Tensor) -> bool:
    """Whether a CPU fast path may run a conv of ``weight`` on ``x`` at all: float32 [B, C, H, W] input and
    weight on the CPU, no autocast to a lower precision (whatever the size)."""
    return (
        x.device.type == "cpu"
        and x.dtype == torch.float32
        and weight.dtype == torch.float32
        and x.dim() == 4
        and not (torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") != torch.float32)
    )


def _fast_allowed(x: Tensor, weight: Tensor) -> bool:
    return cpu_float32_allowed(x, weight) and x.shape[0] * x.shape[-1] * x.shape[-2] >= MIN_PIXELS


def nnpack_op() -> Any:
    """The aten op behind the Winograd convs (for tools that count its FLOPs, e.g. romni-bench)."""
    return torch.ops.aten._nnpack_spatial_convolution


def _nnpack(x: Tensor, weight: Tensor, bias: Tensor | None, padding: tuple[int, int]) -> Tensor:
    return torch._nnpack_spatial_convolution(x.contiguous(), weight.contiguous(), bias, list(padding), [1, 1])


class _WinogradConv(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Tensor | None, padding: tuple[int, int]) -> Tensor:  # noqa: ANN001
        ctx.save_for_backward(x, weight)
        ctx.padding = padding
        ctx.has_bias = bias is not None
        return _nnpack(x, weight, bias, padding)

    @staticmethod
    def backward(ctx, grad: Tensor):  # noqa: ANN001, ANN205
        x, weight = ctx.saved_tensors
        ph, pw = ctx.padding
        kh, kw = weight.shape[-2:]
        grad = grad.contiguous()
        grad_x = grad_w = grad_b = None
        want_x = bool(ctx.needs_input_grad[0])
        # The input gradient is a conv with Cin outputs: Winograd only where it has enough of them. For few inputs
        # (8 -> 128) oneDNN computes the input and weight gradients together in less time than the two apart
        # (BENCHMARKS.md, "Kernel measurements").
        if want_x and weight.shape[1] >= MIN_OUT_CHANNELS:
            try:
                # d(conv)/dx: a full correlation with the flipped kernel, channels swapped.
                flipped = weight.flip(2, 3).transpose(0, 1)
                grad_x = _nnpack(grad, flipped, None, (kh - 1 - ph, kw - 1 - pw))
                want_x = False
            except RuntimeError as err:
                _disable(err)
        want_w = bool(ctx.needs_input_grad[1])
        if want_w and min(weight.shape[:2]) >= WINOGRAD_WGRAD_MIN_CHANNELS and (kh, kw) == (3, 3):
            grad_w = winograd_weight_grad(x, grad, (ph, pw))
            want_w = False
        want_b = ctx.has_bias and bool(ctx.needs_input_grad[2])
        if want_b and not (want_x or want_w):
            # Alone, the bias gradient is a sum (oneDNN's backward would compute the weight gradient for it too).
            grad_b = grad.sum((0, 2, 3))
            want_b = False
        mask = [want_x, want_w, want_b]
        if any(mask):
            gx, gw, grad_b = torch.ops.aten.convolution_backward(
                grad, x, weight, [weight.shape[0]] if ctx.has_bias else None, [1, 1], [ph, pw], [1, 1], False,
                [0, 0], 1, mask,
            )
            if want_x:
                grad_x = gx
            if want_w:
                grad_w = gw
        return grad_x, grad_w, grad_b, None


#: Values of the im2col matrix per chunk of output rows in :func:`_single_input_weight_grad` (4 MB: it stays in the
#: caches; the whole matrix at 4 x 768x800, 5x5, is 61 MB of fresh memory on every call and runs slower:
#: BENCHMARKS.md, "Kernel measurements").
IM2COL_CHUNK_ELEMENTS = 1 << 20


def _single_input_weight_grad(x: Tensor, grad: Tensor, kernel: tuple[int, int], padding: tuple[int, int],
                              stride: int) -> Tensor:
    """The weight gradient [O, kh*kw] of a conv with one input channel: x [B, 1, H, W], grad [B, O, Ho, Wo]; the
    output gradient times the input's im2col, in chunks of output rows."""
    b, _, h, _ = x.shape
    o, ho, wo = grad.shape[1:]
    kh, kw = kernel
    ph, pw = padding
    rows = max(1, IM2COL_CHUNK_ELEMENTS // (b * kh * kw * wo))
    out = x.new_zeros(o, kh * kw)
    for r0 in range(0, ho, rows):
        r1 = min(ho, r0 + rows)
        first, stop = r0 * stride - ph, (r1 - 1) * stride - ph + kh  # the input rows under output rows r0:r1
        slab = x[:, :, max(first, 0) : min(stop, h)]
        if first < 0 or stop > h:
            slab = F.pad(slab, (0, 0, max(-first, 0), max(stop - h, 0)))
        cols = F.unfold(slab, (kh, kw), padding=(0, pw), stride=stride)  # [B, kh*kw, (r1 - r0) * Wo]
        out += torch.matmul(grad[:, :, r0:r1].reshape(b, o, -1), cols.transpose(1, 2)).sum(0)
    return out


class _SingleInputConv(torch.autograd.Function):
    """A conv with ONE input channel (the motion encoder's 7x7 1 -> 64, the extractor's 5x5 stride-2 1 -> C): oneDNN's
    forward, but the weight gradient as the product of the output gradient with the input's im2col ([k*k, pixels],
    small for one channel), several times faster than oneDNN's weight gradient for both (BENCHMARKS.md, "Kernel
    measurements")."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Tensor | None, padding: tuple[int, int],  # noqa: ANN001
                stride: int = 1) -> Tensor:
        ctx.save_for_backward(x, weight)
        ctx.padding = padding
        ctx.stride = stride
        ctx.has_bias = bias is not None
        return F.conv2d(x, weight, bias, stride, padding)

    @staticmethod
    def backward(ctx, grad: Tensor):  # noqa: ANN001, ANN205
        x, weight = ctx.saved_tensors
        o, _, kh, kw = weight.shape
        grad = grad.contiguous()
        grad_x = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            grad_x = torch.ops.aten.convolution_backward(
                grad, x, weight, None, [ctx.stride] * 2, list(ctx.padding), [1, 1], False, [0, 0], 1,
                [True, False, False])[0]
        if ctx.needs_input_grad[1]:
            grad_w = _single_input_weight_grad(x, grad, (kh, kw), ctx.padding, ctx.stride).view_as(weight)
        if ctx.has_bias and ctx.needs_input_grad[2]:
            grad_b = grad.sum((0, 2, 3))
        return grad_x, grad_w, grad_b, None, None


class _PointwiseConv(torch.autograd.Function):
    """A 1x1 conv: oneDNN's forward, the backward as two matrix products over the pixels (dx = W^T dy, dW = dy x^T),
    several times faster than oneDNN's backward for the update block's 1x1 convs (BENCHMARKS.md, "Kernel
    measurements")."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:  # noqa: ANN001
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None
        return F.conv2d(x, weight, bias)

    @staticmethod
    def backward(ctx, grad: Tensor):  # noqa: ANN001, ANN205
        x, weight = ctx.saved_tensors
        b, i = x.shape[:2]
        o = weight.shape[0]
        g = grad.contiguous().view(b, o, -1)
        grad_x = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            # bmm writes [B, I, pixels] directly (matmul would fold it into one product and transpose the result).
            grad_x = torch.bmm(weight.view(o, i).t().expand(b, i, o), g).view(x.shape)
        if ctx.needs_input_grad[1]:
            xs = x.contiguous().view(b, i, -1)
            grad_w = torch.mm(g[0], xs[0].t()) if b == 1 else torch.bmm(g, xs.transpose(1, 2)).sum(0)
            grad_w = grad_w.view_as(weight)
        if ctx.has_bias and ctx.needs_input_grad[2]:
            grad_b = g.sum((0, 2))
        return grad_x, grad_w, grad_b


def single_output_conv2d(x: Tensor, weight: Tensor, bias: Tensor | None, padding: tuple[int, int]) -> Tensor:
    """A conv with ONE output channel (the residual depth head, 128 -> 1, 3x3) as a 1x1 conv to kh*kw maps and
    their shifted sum (several times faster than oneDNN's direct kernel for it: BENCHMARKS.md, "Kernel
    measurements"). Differentiable."""
    b, _, h, w = x.shape
    kh, kw = weight.shape[-2:]
    ph, pw = padding
    taps = conv2d(x, weight[0].permute(1, 2, 0).reshape(kh * kw, -1, 1, 1), None, 0)  # [B, kh*kw, h, w]
    taps = F.pad(taps, (pw, pw, ph, ph))
    ho, wo = h + 2 * ph - kh + 1, w + 2 * pw - kw + 1
    out = taps[:, :1, :ho, :wo].clone() if bias is None else taps[:, :1, :ho, :wo] + bias.view(1, 1, 1, 1)
    for k in range(1, kh * kw):
        i, j = divmod(k, kw)
        out = out + taps[:, k : k + 1, i : i + ho, j : j + wo]
    return out


def would_use_winograd(x: Tensor, weight: Tensor) -> bool:
    """Whether :func:`conv2d` runs a 3x3 conv of ``weight`` [Cout, Cin, 3, 3] on ``x`` [B, Cin, h, w] as a Winograd
    (NNPACK) conv, which wants NCHW inputs (callers choose their layout by it)."""
    return (tuple(weight.shape[-2:]) == (3, 3) and weight.shape[0] >= MIN_OUT_CHANNELS and _fast_allowed(x, weight)
            and winograd_enabled())


def conv2d(x: Tensor, weight: Tensor, bias: Tensor | None, padding: tuple[int, int] | int, stride: int = 1) -> Tensor:
    """``F.conv2d(x, weight, bias, stride, padding)`` (no dilation, one group), Winograd where possible.

    ``padding`` must not exceed ``kernel - 1`` (true for 'same' padding). Strided convs take only the
    one-input-channel path (its im2col weight gradient), else ``F.conv2d``.
    """
    pad = (padding, padding) if isinstance(padding, int) else (int(padding[0]), int(padding[1]))
    if _fast_allowed(x, weight):
        kh, kw = weight.shape[-2:]
        needs_grad = torch.is_grad_enabled() and (
            x.requires_grad or weight.requires_grad or (bias is not None and bias.requires_grad))
        if stride == 1 and weight.shape[0] == 1 and kh * kw > 1:
            return single_output_conv2d(x, weight, bias, pad)
        if weight.shape[1] == 1 and kh * kw > 1 and torch.is_grad_enabled() and weight.requires_grad:
            return _SingleInputConv.apply(x, weight, bias, pad, stride)
        if stride == 1 and (kh, kw) == (1, 1) and pad == (0, 0) and needs_grad:
            return _PointwiseConv.apply(x, weight, bias)
        if stride == 1 and pad[0] <= 2 and pad[1] <= 2 and would_use_winograd(x, weight):
            try:
                if needs_grad:
                    return _WinogradConv.apply(x, weight, bias, pad)
                return _nnpack(x, weight, bias, pad)
            except RuntimeError as err:
                _disable(err)
    return F.conv2d(x, weight, bias, stride, pad)
