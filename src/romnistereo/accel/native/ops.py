"""The C kernels as ``torch.library`` operators (namespace ``romni``), their availability checks and Python entry
points.

Operators (float32 CPU tensors unless noted; ``!``: written in place):

- ``romni::corr_lookup(Tensor flat, Tensor pos, Tensor first, Tensor size, int radius) -> Tensor`` and
  ``romni::corr_lookup_backward(Tensor(a!) buffer, Tensor grad, Tensor pos, Tensor first, Tensor size,
  int radius) -> ()``: the correlation pyramid's lookup and its gradient (``corr.c``); first / size int64.
- ``romni::blend_backward(Tensor? g_ref, Tensor? g_corr, Tensor other, Tensor diff, Tensor hidden, Tensor weight,
  Tensor w2, float inv, bool second, Tensor(a!) g_vol, Tensor(b!)? g_hid) -> Tensor``: one opposite-adaptive
  blend's backward pass (``volumes.c``); returns float64 sums.
- ``romni::smallconv3x3(Tensor x, Tensor weight, Tensor? bias, int dilation) -> Tensor`` (differentiable in x,
  weight and bias) and ``romni::smallconv3x3_weight_grad(Tensor x, Tensor grad, int dilation) -> (Tensor,
  Tensor)``: the 4 -> 4 channel 3x3 convs (``smallconv.c``), channels-last.
- ``romni::winograd_tiles(Tensor x, Tensor grad, int ph, int pw, int y0, int rows, Tensor(a!) u,
  Tensor(b!) v) -> ()``: one band of the Winograd weight gradient's tile transforms (``winograd.c``).

Every operator checks the device, dtype, shape and layout of its tensors (and the values that index memory)
before a pointer reaches C, raising a ``ValueError`` that names the operator and the argument; its fake (meta)
implementation checks the same and gives the output shapes, so the operators trace under ``torch.compile`` and
show up by name in the profiler. They are defined with ``torch.library.Library.define`` and a Python kernel
rather than ``torch.library.custom_op``, whose Python dispatch layers cost several times more per call
(BENCHMARKS.md, "Kernel measurements"): the lookup and the tile transforms run dozens of times per training step.
In-place arguments get their autograd version bumped, as ``custom_op`` would. ``romni::smallconv3x3`` has its
derivative registered with ``torch.library.register_autograd``; the others refuse tensors that require grad while
grad mode is on (autograd would pass zeros back through them): they are parts of backward passes, or, for the
lookup, its gradient is ``romni::corr_lookup_backward``, which callers accumulate over many lookups into one buffer.

Importing this module only registers the operators: the C libraries are built and loaded on an operator's first
call or an availability check (``*_available()``), which says False, with one ``RuntimeWarning`` per kernel
family, where they cannot be built.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import torch
from torch import Tensor
from torch.autograd.graph import increment_version

from romnistereo.accel.native.build import (
    VolumeKernels,
    corr_kernels,
    failure,
    run_parts,
    share,
    smallconv_kernels,
    volume_kernels,
    winograd_kernels,
)

#: Samples per pixel the correlation kernels' stack buffers hold (``MAX_CHANNELS`` in ``corr.c``).
CORR_MAX_CHANNELS = 256
#: Channels the blend kernel's stack buffer holds (``MAX_CHANNELS`` in ``volumes.c``).
BLEND_MAX_CHANNELS = VolumeKernels.max_channels
#: The one channel count of the small-conv kernels (in and out).
SMALLCONV_CHANNELS = 4

_F32, _I64 = torch.float32, torch.int64
K = TypeVar("K")

#: The namespace's library: it holds the registrations for the life of the process.
_LIB = torch.library.Library("romni", "DEF")


def _define(schema: str, kernel: Callable[..., object], fake: Callable[..., object]) -> torch._ops.OpOverload:
    """Define ``romni::<schema>`` with its kernel (for every device: it checks the device itself) and its fake
    implementation; returns the operator's default overload."""
    name = schema.split("(", 1)[0]
    _LIB.define(schema)
    _LIB.impl(name, kernel, "CompositeExplicitAutograd")
    torch.library.register_fake(f"romni::{name}", fake, lib=_LIB)
    return getattr(torch.ops.romni, name).default


# ---------------------------------------------------------------------------------------------------- availability


def corr_available() -> bool:
    """Whether the correlation lookup kernels can run here (built, loaded)."""
    return corr_kernels() is not None


def blend_available(channels: int) -> bool:
    """Whether the fused blend backward can run here for ``channels`` channels."""
    return volume_kernels() is not None and channels <= BLEND_MAX_CHANNELS


def smallconv_available() -> bool:
    """Whether the 4-channel conv kernels are built with AVX2 + FMA here (the scalar build is correct but slower
    than oneDNN, so it does not count)."""
    kernels = smallconv_kernels()
    return kernels is not None and kernels.vectorised


def winograd_available() -> bool:
    """Whether the Winograd weight gradient's tile-transform kernels can run here (built, loaded)."""
    return winograd_kernels() is not None


# -------------------------------------------------------------------------------------------------------- checks


def _check(op: str, name: str, t: Tensor, shape: tuple[int, ...] | int, dtype: torch.dtype = _F32,
           channels_last: bool = False) -> None:
    """Raise ``ValueError`` unless ``t`` is a CPU tensor of ``dtype`` and ``shape`` (an int: only that many
    dimensions), contiguous (or channels-last contiguous)."""
    # One pass of cheap attribute reads for the usual case (t.is_cpu is False for fake tensors: ask their device).
    if ((t.is_cpu or t.device.type == "cpu") and t.dtype == dtype
            and (t.ndim == shape if isinstance(shape, int) else t.shape == shape)
            and (t.is_contiguous(memory_format=torch.channels_last) if channels_last else t.is_contiguous())):
        return
    if t.device.type != "cpu":
        raise ValueError(f"{op}: {name} must be a CPU tensor, got one on {t.device}")
    if t.dtype != dtype:
        raise ValueError(f"{op}: {name} must be {dtype}, got {t.dtype}")
    if isinstance(shape, int):
        if t.dim() != shape:
            raise ValueError(f"{op}: {name} must have {shape} dimensions, got shape {list(t.shape)}")
    elif t.shape != shape:
        raise ValueError(f"{op}: {name} must have shape {list(shape)}, got {list(t.shape)}")
    layout = "channels-last contiguous" if channels_last else "contiguous"
    raise ValueError(f"{op}: {name} must be {layout}, got strides {t.stride()}")


def _no_grad(op: str, *tensors: Tensor | None) -> None:
    """Raise unless autograd can ignore ``op``: through an operator without a derivative it would pass zeros
    back, with only a warning."""
    if torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in tensors):
        raise RuntimeError(f"{op} has no derivative: call it under torch.no_grad() or on tensors that do not "
                           "require grad")


def _need(kernels: K | None, family: str, op: str) -> K:
    if kernels is None:
        raise RuntimeError(f"{op}: the C kernels ({family}.c) are unavailable here ({failure(family)}); check "
                           f"{'blend' if family == 'volumes' else family}_available() before calling it")
    return kernels


def _check_corr(op: str, rows: str, flat: Tensor, pos: Tensor, first: Tensor, size: Tensor,
                radius: int) -> tuple[int, int, int, int, int]:
    """Checks of the lookup's arguments (``rows``: the name of the [B, h, w, P] pyramid argument); returns
    (B, h, w, P, levels)."""
    _check(op, rows, flat, 4)
    b, h, w, p = flat.shape
    _check(op, "pos", pos, (b, h, w))
    _check(op, "first", first, 1, _I64)
    levels = first.shape[0]
    _check(op, "size", size, (levels,), _I64)
    if radius < 0:
        raise ValueError(f"{op}: radius must be >= 0, got {radius}")
    if levels * (2 * radius + 1) > CORR_MAX_CHANNELS:
        raise ValueError(f"{op}: levels * (2 radius + 1) must be at most {CORR_MAX_CHANNELS}, got {levels} levels "
                         f"of radius {radius}")
    return b, h, w, p, levels


def _check_tables(op: str, first: Tensor, size: Tensor, planes: int) -> None:
    """Every level's planes, with a zero plane on either side, must lie inside the P = ``planes`` of a row."""
    for lvl, (f, n) in enumerate(zip(first.tolist(), size.tolist())):
        if n < 0 or f < 1 or f + n + 1 > planes:
            raise ValueError(f"{op}: level {lvl} (first[{lvl}] = {f}, size[{lvl}] = {n}) must have its planes and "
                             f"a zero plane on either side inside the {planes} planes of a row: need size >= 0, "
                             f"first >= 1 and first + size + 1 <= {planes}")


# ------------------------------------------------------------------------------------------- correlation lookup


def _corr_lookup(flat: Tensor, pos: Tensor, first: Tensor, size: Tensor, radius: int) -> Tensor:
    op = "romni::corr_lookup"
    b, h, w, p, levels = _check_corr(op, "flat", flat, pos, first, size, radius)
    _check_tables(op, first, size, p)
    # No autograd formula (a Python autograd kernel would add to every call's cost: BENCHMARKS.md, "Kernel
    # measurements"): callers add the gradients of many lookups into one buffer with corr_lookup_backward.
    _no_grad(op, flat, pos)
    kernels = _need(corr_kernels(), "corr", op)
    out = flat.new_empty(b, levels * (2 * radius + 1), h, w)

    def part(k: int, n: int) -> None:
        kernels.lookup(flat.data_ptr(), pos.data_ptr(), b, h * w, p, levels, first.data_ptr(), size.data_ptr(),
                       radius, *share(b * h * w, k, n), out.data_ptr())

    run_parts(part, b * h * w)
    return out


def _corr_lookup_fake(flat: Tensor, pos: Tensor, first: Tensor, size: Tensor, radius: int) -> Tensor:
    b, h, w, _, levels = _check_corr("romni::corr_lookup", "flat", flat, pos, first, size, radius)
    return flat.new_empty(b, levels * (2 * radius + 1), h, w)


def _corr_lookup_backward(buffer: Tensor, grad: Tensor, pos: Tensor, first: Tensor, size: Tensor,
                          radius: int) -> None:
    op = "romni::corr_lookup_backward"
    b, h, w, p, levels = _check_corr(op, "buffer", buffer, pos, first, size, radius)
    _check(op, "grad", grad, (b, levels * (2 * radius + 1), h, w))
    _check_tables(op, first, size, p)
    _no_grad(op, buffer, grad)
    kernels = _need(corr_kernels(), "corr", op)

    def part(k: int, n: int) -> None:
        kernels.lookup_backward(grad.data_ptr(), pos.data_ptr(), b, h * w, p, levels, first.data_ptr(),
                                size.data_ptr(), radius, *share(b * h * w, k, n), buffer.data_ptr())

    run_parts(part, b * h * w)
    increment_version(buffer)


def _corr_lookup_backward_fake(buffer: Tensor, grad: Tensor, pos: Tensor, first: Tensor, size: Tensor,
                               radius: int) -> None:
    op = "romni::corr_lookup_backward"
    b, h, w, _, levels = _check_corr(op, "buffer", buffer, pos, first, size, radius)
    _check(op, "grad", grad, (b, levels * (2 * radius + 1), h, w))


_LOOKUP = _define("corr_lookup(Tensor flat, Tensor pos, Tensor first, Tensor size, int radius) -> Tensor",
                  _corr_lookup, _corr_lookup_fake)
_LOOKUP_BACKWARD = _define("corr_lookup_backward(Tensor(a!) buffer, Tensor grad, Tensor pos, Tensor first, "
                           "Tensor size, int radius) -> ()", _corr_lookup_backward, _corr_lookup_backward_fake)


def corr_lookup(flat: Tensor, pos: Tensor, first: Tensor, size: Tensor, radius: int) -> Tensor:
    """Sample the correlation pyramid: flat [B, h, w, P] float32, pos [B, h, w] float32 (level-0 planes),
    first / size [L] int64 (each level's first real plane in P, its plane count) -> [B, L * (2r + 1), h, w]."""
    return _LOOKUP(flat, pos.contiguous(), first, size, radius)


def corr_lookup_backward_(buffer: Tensor, grad: Tensor, pos: Tensor, first: Tensor, size: Tensor,
                          radius: int) -> None:
    """Add the gradient of :func:`corr_lookup` for grad [B, L * (2r + 1), h, w] into buffer [B, h, w, P] in place;
    every pixel's row is its own, so the threads' pixel ranges never collide."""
    _LOOKUP_BACKWARD(buffer, grad.contiguous(), pos.contiguous(), first, size, radius)


# ------------------------------------------------------------------------------------------------ blend backward


def _check_blend(g_ref: Tensor | None, g_corr: Tensor | None, other: Tensor, diff: Tensor, hidden: Tensor,
                 weight: Tensor, w2: Tensor, second: bool, g_vol: Tensor, g_hid: Tensor | None) -> tuple[int, int]:
    """Checks of the blend backward's arguments; returns (points, C)."""
    op = "romni::blend_backward"
    _check(op, "other", other, 2)
    points, c = other.shape
    if c > BLEND_MAX_CHANNELS:
        raise ValueError(f"{op}: other must have at most {BLEND_MAX_CHANNELS} channels, got {c}")
    for name, t in (("diff", diff), ("hidden", hidden), ("g_vol", g_vol), ("g_ref", g_ref), ("g_hid", g_hid)):
        if t is not None:
            _check(op, name, t, (points, c))
    if g_hid is None and not second:
        raise ValueError(f"{op}: g_hid must be given unless second is True")
    if g_corr is not None:
        _check(op, "g_corr", g_corr, (points,))
    _check(op, "weight", weight, (points,))
    _check(op, "w2", w2, (c,))
    return points, c


def _blend_backward(g_ref: Tensor | None, g_corr: Tensor | None, other: Tensor, diff: Tensor, hidden: Tensor,
                    weight: Tensor, w2: Tensor, inv: float, second: bool, g_vol: Tensor,
                    g_hid: Tensor | None) -> Tensor:
    points, c = _check_blend(g_ref, g_corr, other, diff, hidden, weight, w2, second, g_vol, g_hid)
    _no_grad("romni::blend_backward", g_ref, g_corr, other, diff, hidden, weight, w2, g_vol, g_hid)
    kernels = _need(volume_kernels(), "volumes", "romni::blend_backward")

    def ptr(t: Tensor | None) -> int | None:
        return None if t is None else t.data_ptr()

    def part(k: int, n: int) -> Tensor:
        sums = torch.zeros(2 * c + 1, dtype=torch.float64)  # this part's own partial sums
        kernels.blend_backward(ptr(g_ref), ptr(g_corr), other.data_ptr(), diff.data_ptr(), hidden.data_ptr(),
                               weight.data_ptr(), w2.data_ptr(), c, inv, *share(points, k, n), int(second),
                               g_vol.data_ptr(), ptr(g_hid), sums.data_ptr())
        return sums

    parts = run_parts(part, points)
    increment_version(g_vol if g_hid is None else (g_vol, g_hid))
    return parts[0] if len(parts) == 1 else torch.stack(parts).sum(0)


def _blend_backward_fake(g_ref: Tensor | None, g_corr: Tensor | None, other: Tensor, diff: Tensor, hidden: Tensor,
                         weight: Tensor, w2: Tensor, inv: float, second: bool, g_vol: Tensor,
                         g_hid: Tensor | None) -> Tensor:
    _, c = _check_blend(g_ref, g_corr, other, diff, hidden, weight, w2, second, g_vol, g_hid)
    return other.new_empty(2 * c + 1, dtype=torch.float64)


_BLEND_BACKWARD = _define("blend_backward(Tensor? g_ref, Tensor? g_corr, Tensor other, Tensor diff, Tensor hidden, "
                          "Tensor weight, Tensor w2, float inv, bool second, Tensor(a!) g_vol, Tensor(b!)? g_hid) "
                          "-> Tensor", _blend_backward, _blend_backward_fake)


def blend_backward(g_ref: Tensor | None, g_corr: Tensor | None, other: Tensor, diff: Tensor, hidden: Tensor,
                   weight: Tensor, w2: Tensor, inv: float, second: bool, g_vol: Tensor,
                   g_hid: Tensor | None) -> Tensor:
    """One opposite-adaptive blend's backward over all points (``volumes.c``), all float32 contiguous: g_ref
    [points, C] or None, g_corr [points] or None, the other blend's output [points, C], diff [points, C], hidden
    [points, C], weight [points], w2 [C]; inv = 1 / sqrt(C). Writes g_vol (G w, or G (1 - w) with ``second``) and
    g_hid [points, C] (None allowed with ``second``); returns the float64 sums [2C + 1] (b1's, w2's and b2's
    gradients; zeros with ``second``)."""
    return _BLEND_BACKWARD(g_ref, g_corr, other, diff, hidden, weight, w2, inv, second, g_vol, g_hid)


# ---------------------------------------------------------------------------------------- 4-channel 3x3 convs


def _check_smallconv(op: str, x: Tensor, dilation: int) -> tuple[int, int, int]:
    """Checks of the conv input [N, 4, H, W] (channels-last) and the dilation; returns (N, H, W)."""
    _check(op, "x", x, 4, channels_last=True)
    n, c, h, w = x.shape
    if c != SMALLCONV_CHANNELS:
        raise ValueError(f"{op}: x must have {SMALLCONV_CHANNELS} channels ([N, 4, H, W]), got shape {list(x.shape)}")
    if dilation < 1:
        raise ValueError(f"{op}: dilation must be >= 1, got {dilation}")
    return n, h, w


def _check_smallconv_params(op: str, weight: Tensor, bias: Tensor | None) -> None:
    c = SMALLCONV_CHANNELS
    # The weight and bias are copied into the kernels' layout, so any strides do.
    for name, t, shape in (("weight", weight, (c, c, 3, 3)), ("bias", bias, (c,))):
        if t is None:
            continue
        if t.device.type != "cpu" or t.dtype != _F32 or t.shape != shape:
            raise ValueError(f"{op}: {name} must be a float32 CPU tensor of shape {list(shape)}, got {t.dtype} "
                             f"{list(t.shape)} on {t.device}")


def _smallconv3x3(x: Tensor, weight: Tensor, bias: Tensor | None, dilation: int) -> Tensor:
    op = "romni::smallconv3x3"
    n, h, w = _check_smallconv(op, x, dilation)
    _check_smallconv_params(op, weight, bias)
    kernels = _need(smallconv_kernels(), "smallconv", op)
    taps = weight.permute(2, 3, 1, 0).contiguous()  # [9 taps (ky, kx), 4 in, 4 out]
    b = bias.contiguous() if bias is not None else None
    out = torch.empty_like(x, memory_format=torch.channels_last)

    def part(k: int, parts: int) -> None:
        kernels.forward(x.data_ptr(), taps.data_ptr(), b.data_ptr() if b is not None else None, n, h, w, dilation,
                        *share(n * h, k, parts), out.data_ptr())

    run_parts(part, n * h)
    return out


def _smallconv3x3_fake(x: Tensor, weight: Tensor, bias: Tensor | None, dilation: int) -> Tensor:
    _check_smallconv("romni::smallconv3x3", x, dilation)
    _check_smallconv_params("romni::smallconv3x3", weight, bias)
    return torch.empty_like(x, memory_format=torch.channels_last)


def _smallconv3x3_weight_grad(x: Tensor, grad: Tensor, dilation: int) -> tuple[Tensor, Tensor]:
    op = "romni::smallconv3x3_weight_grad"
    n, h, w = _check_smallconv(op, x, dilation)
    _check(op, "grad", grad, x.shape, channels_last=True)
    _no_grad(op, x, grad)
    kernels = _need(smallconv_kernels(), "smallconv", op)
    c = SMALLCONV_CHANNELS

    def part(k: int, parts: int) -> Tensor:
        sums = torch.zeros(9 * c * c + c, dtype=torch.float64)
        kernels.weight_grad(x.data_ptr(), grad.data_ptr(), n, h, w, dilation, *share(n * h, k, parts),
                            sums.data_ptr())
        return sums

    parts = run_parts(part, n * h)
    sums = (parts[0] if len(parts) == 1 else torch.stack(parts).sum(0)).to(x.dtype)
    # sums[(t * 4 + i) * 4 + o], t = (ky, kx): [ky, kx, in, out] -> [out, in, ky, kx].
    weight = sums[: 9 * c * c].view(3, 3, c, c).permute(3, 2, 0, 1).contiguous()
    return weight, sums[9 * c * c :].clone()


def _smallconv3x3_weight_grad_fake(x: Tensor, grad: Tensor, dilation: int) -> tuple[Tensor, Tensor]:
    op = "romni::smallconv3x3_weight_grad"
    _check_smallconv(op, x, dilation)
    _check(op, "grad", grad, x.shape, channels_last=True)
    c = SMALLCONV_CHANNELS
    return x.new_empty(c, c, 3, 3), x.new_empty(c)


def _smallconv_setup(ctx: torch.autograd.function.FunctionCtx, inputs: tuple, output: Tensor) -> None:
    x, weight, bias, dilation = inputs
    ctx.save_for_backward(x, weight)
    ctx.dilation, ctx.has_bias = dilation, bias is not None


def _smallconv_grad(ctx: torch.autograd.function.FunctionCtx, grad: Tensor) -> tuple:
    x, weight = ctx.saved_tensors
    d = ctx.dilation
    grad = grad.contiguous(memory_format=torch.channels_last)
    grad_x = grad_w = grad_b = None
    if ctx.needs_input_grad[0]:
        # d(conv)/dx: the same "same" conv of the output gradient with the flipped kernel, channels swapped.
        grad_x = _SMALLCONV(grad, weight.flip(2, 3).transpose(0, 1), None, d)
    want_b = ctx.has_bias and ctx.needs_input_grad[2]
    if ctx.needs_input_grad[1] or want_b:
        grad_w, grad_b = _SMALLCONV_WEIGHT_GRAD(x, grad, d)
        grad_w = grad_w if ctx.needs_input_grad[1] else None
        grad_b = grad_b if want_b else None
    return grad_x, grad_w, grad_b, None


_SMALLCONV = _define("smallconv3x3(Tensor x, Tensor weight, Tensor? bias, int dilation) -> Tensor", _smallconv3x3,
                     _smallconv3x3_fake)
_SMALLCONV_WEIGHT_GRAD = _define("smallconv3x3_weight_grad(Tensor x, Tensor grad, int dilation) -> (Tensor, Tensor)",
                                 _smallconv3x3_weight_grad, _smallconv3x3_weight_grad_fake)
torch.library.register_autograd("romni::smallconv3x3", _smallconv_grad, setup_context=_smallconv_setup, lib=_LIB)


def smallconv3x3(x: Tensor, weight: Tensor, bias: Tensor | None, dilation: int) -> Tensor:
    """``F.conv2d(x, weight, bias, 1, dilation, dilation)`` for x [N, 4, H, W] float32 channels-last, weight
    [4, 4, 3, 3], bias [4] or None: channels-last [N, 4, H, W], differentiable in x, weight and bias."""
    return _SMALLCONV(x, weight, bias, dilation)


def smallconv3x3_weight_grad(x: Tensor, grad: Tensor, dilation: int) -> tuple[Tensor, Tensor]:
    """(weight gradient [4, 4, 3, 3], bias gradient [4]) of :func:`smallconv3x3` at input ``x`` for the output
    gradient ``grad`` (both [N, 4, H, W] float32 channels-last); summed in float64 over threads."""
    return _SMALLCONV_WEIGHT_GRAD(x, grad, dilation)


# ------------------------------------------------------------------------------------- Winograd tile transforms


def _check_tiles(x: Tensor, grad: Tensor, ph: int, pw: int, y0: int, rows: int, u: Tensor,
                 v: Tensor) -> tuple[int, int]:
    """Checks of the tile transforms' arguments; returns (tile columns tx, tiles in the band)."""
    op = "romni::winograd_tiles"
    _check(op, "x", x, 4)
    b, i, h, w = x.shape
    if not (0 <= ph <= 2 and 0 <= pw <= 2):
        raise ValueError(f"{op}: the padding (ph, pw) of a 3x3 conv must lie in 0 .. 2, got ({ph}, {pw})")
    _check(op, "grad", grad, 4)
    o = grad.shape[1]
    _check(op, "grad", grad, (b, o, h + 2 * ph - 2, w + 2 * pw - 2))  # the output of x's conv
    if y0 < 0 or rows < 0:
        raise ValueError(f"{op}: y0 and rows must be >= 0, got {y0} and {rows}")
    tx = -(-grad.shape[3] // 6)
    tiles = b * rows * tx
    _check(op, "u", u, (64, o, tiles))
    _check(op, "v", v, (64, i, tiles))
    return tx, tiles


def _winograd_tiles(x: Tensor, grad: Tensor, ph: int, pw: int, y0: int, rows: int, u: Tensor, v: Tensor) -> None:
    op = "romni::winograd_tiles"
    tx, _ = _check_tiles(x, grad, ph, pw, y0, rows, u, v)
    _no_grad(op, x, grad, u, v)
    kernels = _need(winograd_kernels(), "winograd", op)
    b, i, h, w = x.shape
    o, ho, wo = grad.shape[1:]

    def part(k: int, n: int) -> int:
        return kernels.input_tiles(x.data_ptr(), b, i, h, w, ph, pw, y0, rows, tx, *share(i, k, n),
                                   v.data_ptr()) | kernels.grad_tiles(
            grad.data_ptr(), b, o, ho, wo, y0, rows, tx, *share(o, k, n), u.data_ptr())

    failed = any(run_parts(part, min(i, o)))
    increment_version((u, v))
    if failed:
        raise MemoryError(f"{op}: the tile kernel could not allocate its scratch buffer")


def _winograd_tiles_fake(x: Tensor, grad: Tensor, ph: int, pw: int, y0: int, rows: int, u: Tensor,
                         v: Tensor) -> None:
    _check_tiles(x, grad, ph, pw, y0, rows, u, v)


_TILES = _define("winograd_tiles(Tensor x, Tensor grad, int ph, int pw, int y0, int rows, Tensor(a!) u, "
                 "Tensor(b!) v) -> ()", _winograd_tiles, _winograd_tiles_fake)


def winograd_tiles_(x: Tensor, grad: Tensor, padding: tuple[int, int], y0: int, rows: int, u: Tensor,
                    v: Tensor) -> None:
    """The transformed tiles of tile rows y0 .. y0 + rows for the weight gradient of a 3x3, stride-1 conv with
    ``padding`` (ph, pw) of x [B, I, H, W] (its output gradient grad [B, O, Ho, Wo]): u [64, O, T] = A dY A^T of
    the 6x6 output-gradient tiles (zeros past its edges), v [64, I, T] = B^T X B of the 8x8 input tiles under
    them (stride 6, zeros outside x); T = B * rows * tx tiles, tx = ceil(Wo / 6), tile (b * rows + r) * tx + k,
    transform point i * 8 + j. The channels are split over torch's intra-op thread count."""
    _TILES(x, grad, padding[0], padding[1], y0, rows, u, v)
