"""Faster convolutions for the update block on CPU, with exact fallbacks.

Why. With batch size 1 PyTorch routes every CPU conv to oneDNN's direct algorithm (it only picks NNPACK from
batch 16 on). The update block's 3x3 convs (128->127, 64->64, ...) at 1/2 resolution are ~95 % of the model's
arithmetic; on this AVX2 CPU NNPACK's Winograd F(6x6, 3x3) kernels run them 2-3.8x faster than oneDNN, and the
residual head's single-output 3x3 conv, which oneDNN runs ~5x below its normal rate, is 4x faster as a 1x1 conv
to its 9 taps plus a shifted sum (BENCHMARKS.md). Both change the rounding only (Winograd: relative error ~1e-5 of
the output's scale); test-mode predictions stay within the model's tolerance against the official code.

What. :func:`conv2d` is ``F.conv2d`` (stride 1, no dilation, one group) taking those paths where it can: CPU,
float32, no autocast to a lower precision, at least :data:`MIN_PIXELS` output pixels, not switched off
(``ROMNI_FAST_CONV=0`` or :func:`set_fast_conv`); Winograd also needs a 3x3 kernel, at least
:data:`MIN_OUT_CHANNELS` outputs and NNPACK (present and initialised). Anything else, or an NNPACK error (then it
is switched off for the process with a warning), is ``F.conv2d``. Gradients: the input gradient is again a
Winograd conv (of the output gradient with the flipped, transposed kernel); weight and bias gradients come from
PyTorch's ``convolution_backward``.
"""

from __future__ import annotations

import os
import threading
import warnings

import torch
import torch.nn.functional as F
from torch import Tensor

_state = {"enabled": os.environ.get("ROMNI_FAST_CONV", "1").lower() not in ("0", "false", "off", "no"),
          "ready": None}
_lock = threading.Lock()


def set_fast_conv(enabled: bool) -> None:
    """Switch the fast paths on or off for this process (on by default; ``ROMNI_FAST_CONV=0`` starts them off)."""
    _state["enabled"] = bool(enabled)


def fast_conv_enabled() -> bool:
    """Whether :func:`conv2d` may take its fast paths."""
    return bool(_state["enabled"])


def winograd_enabled() -> bool:
    """Whether :func:`conv2d` may use NNPACK (enabled, compiled in and initialised)."""
    if not _state["enabled"]:
        return False
    if _state["ready"] is None:
        with _lock:
            if _state["ready"] is None:
                try:
                    # _nnpack_available() also initialises NNPACK; without it every NNPACK call fails.
                    _state["ready"] = bool(torch._nnpack_available())
                except Exception:  # noqa: BLE001 - a build without the op
                    _state["ready"] = False
    return bool(_state["ready"])


def _disable(err: Exception) -> None:
    if _state["ready"]:
        warnings.warn(f"NNPACK convolution failed ({err}); using torch's default convolution from now on",
                      RuntimeWarning, stacklevel=3)
    _state["ready"] = False


#: Feature maps with fewer pixels (batch x h x w) stay on torch's default path: the absolute gain there is below
#: a millisecond per conv, and small inputs (unit tests, comparisons) keep oneDNN's rounding.
MIN_PIXELS = 2048
#: Convs with fewer output channels stay on the default path: NNPACK gains nothing there (16 -> 16 at 80x320:
#: 2.4 vs 2.2 ms), while from 24 outputs on it does (C = 4's fused GRU gates, 140 -> 24: 17.9 vs 24.7 ms).
MIN_OUT_CHANNELS = 24


def _fast_allowed(x: Tensor, weight: Tensor) -> bool:
    return (
        x.device.type == "cpu"
        and x.dtype == torch.float32
        and weight.dtype == torch.float32
        and x.dim() == 4
        and x.shape[0] * x.shape[-1] * x.shape[-2] >= MIN_PIXELS
        and not (torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") != torch.float32)
        and _state["enabled"]
    )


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
        if want_x:
            try:
                # d(conv)/dx: a full correlation with the flipped kernel, channels swapped.
                flipped = weight.flip(2, 3).transpose(0, 1)
                grad_x = _nnpack(grad, flipped, None, (kh - 1 - ph, kw - 1 - pw))
                want_x = False
            except RuntimeError as err:
                _disable(err)
        mask = [want_x, bool(ctx.needs_input_grad[1]), ctx.has_bias and bool(ctx.needs_input_grad[2])]
        if any(mask):
            gx, grad_w, grad_b = torch.ops.aten.convolution_backward(
                grad, x, weight, [weight.shape[0]] if ctx.has_bias else None, [1, 1], [ph, pw], [1, 1], False,
                [0, 0], 1, mask,
            )
            if want_x:
                grad_x = gx
        return grad_x, grad_w, grad_b, None


def single_output_conv2d(x: Tensor, weight: Tensor, bias: Tensor | None, padding: tuple[int, int]) -> Tensor:
    """A conv with ONE output channel (the residual depth head, 128 -> 1, 3x3) as a 1x1 conv to kh*kw maps and
    their shifted sum (4x faster than oneDNN's direct kernel for it, see BENCHMARKS.md). Differentiable."""
    b, _, h, w = x.shape
    kh, kw = weight.shape[-2:]
    ph, pw = padding
    taps = F.conv2d(x, weight[0].permute(1, 2, 0).reshape(kh * kw, -1, 1, 1))  # [B, kh*kw, h, w]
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


def conv2d(x: Tensor, weight: Tensor, bias: Tensor | None, padding: tuple[int, int] | int) -> Tensor:
    """``F.conv2d(x, weight, bias, stride=1, padding=padding)`` (no dilation, one group), Winograd where possible.

    ``padding`` must not exceed ``kernel - 1`` (true for 'same' padding).
    """
    pad = (padding, padding) if isinstance(padding, int) else (int(padding[0]), int(padding[1]))
    if _fast_allowed(x, weight):
        kh, kw = weight.shape[-2:]
        if weight.shape[0] == 1 and kh * kw > 1:
            return single_output_conv2d(x, weight, bias, pad)
        if pad[0] <= 2 and pad[1] <= 2 and would_use_winograd(x, weight):
            try:
                if torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad
                                                or (bias is not None and bias.requires_grad)):
                    return _WinogradConv.apply(x, weight, bias, pad)
                return _nnpack(x, weight, bias, pad)
            except RuntimeError as err:
                _disable(err)
    return F.conv2d(x, weight, bias, 1, pad)
