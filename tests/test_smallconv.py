"""The 4-channel 3x3 conv kernels (accel/smallconv.py, native/smallconv.c) against F.conv2d, and their use."""

from __future__ import annotations

import ctypes
import os
import shutil
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from romnistereo.accel import accelerate, native, smallconv
from romnistereo.accel.native import build
from romnistereo.model import UnaryExtractor


@pytest.fixture
def kernels() -> None:
    if not native.smallconv_available():
        pytest.skip("no AVX2 + FMA build of smallconv.c here (no compiler, or another CPU)")


def _channels_last(*shape: int, seed: int) -> torch.Tensor:
    x = torch.randn(*shape, generator=torch.Generator().manual_seed(seed))
    return x.contiguous(memory_format=torch.channels_last)


# Widths: all border (w <= 2d), the pair loop only, blocks of 8 + pairs + a scalar tail.
@pytest.mark.parametrize(("n", "h", "w", "d"), [(1, 3, 2, 1), (2, 5, 7, 2), (1, 6, 5, 4), (2, 9, 31, 1),
                                                 (1, 8, 29, 3), (3, 12, 40, 4)])
@pytest.mark.parametrize("with_bias", [True, False])
def test_conv_and_gradients_match_conv2d(kernels: None, n: int, h: int, w: int, d: int,
                                         with_bias: bool) -> None:
    x = _channels_last(n, 4, h, w, seed=0).requires_grad_()
    weight = torch.randn(4, 4, 3, 3, generator=torch.Generator().manual_seed(1), requires_grad=True)
    bias = torch.randn(4, generator=torch.Generator().manual_seed(2), requires_grad=True) if with_bias else None
    out = smallconv.conv3x3(x, weight, bias, d)
    ref = F.conv2d(x, weight, bias, 1, d, d)
    assert out.shape == ref.shape and out.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    g = torch.randn(ref.shape, generator=torch.Generator().manual_seed(3))
    inputs = (x, weight, bias) if with_bias else (x, weight)
    got, want = torch.autograd.grad(out, inputs, g), torch.autograd.grad(ref, inputs, g)
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-4)


def test_no_grad_forward_matches_and_needs_no_graph(kernels: None) -> None:
    x = _channels_last(2, 4, 10, 24, seed=4)
    weight, bias = torch.randn(4, 4, 3, 3), torch.randn(4)
    with torch.no_grad():
        out = smallconv.conv3x3(x, weight, bias, 2)
    assert out.grad_fn is None
    torch.testing.assert_close(out, F.conv2d(x, weight, bias, 1, 2, 2), rtol=1e-5, atol=1e-5)


def test_supports_only_its_layers(kernels: None, monkeypatch: pytest.MonkeyPatch) -> None:
    conv = torch.nn.Conv2d(4, 4, 3, padding=2, dilation=2)
    x = _channels_last(1, 4, 8, 8, seed=5)
    assert smallconv.supports(x, conv)
    assert not smallconv.supports(x.contiguous(), conv)  # NCHW
    assert not smallconv.supports(x.double(), conv)
    assert not smallconv.supports(x, torch.nn.Conv2d(4, 4, 3, padding=1, dilation=2))  # not "same"
    assert not smallconv.supports(x, torch.nn.Conv2d(4, 4, 3, stride=2, padding=1))
    assert not smallconv.supports(_channels_last(1, 8, 8, 8, seed=6), torch.nn.Conv2d(8, 8, 3, padding=1))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert not smallconv.supports(x, conv)
    # No compiler: one warning, then the reference conv.
    monkeypatch.setattr(build, "_loaded", {})
    monkeypatch.setattr(build, "_failures", {})
    monkeypatch.setattr(build, "default_compiler", lambda: "/nonexistent/cc")
    with pytest.warns(RuntimeWarning, match=r"\(smallconv\.c\).*reference path"):
        assert not smallconv.supports(x, conv)
    assert not smallconv.supports(x, conv)


def test_extractor_at_c4_takes_the_kernels_with_the_same_gradients(kernels: None,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(0)
    ext = UnaryExtractor(4).train()
    assert "extractor.conv_bn_relu" in accelerate(ext)
    images = torch.randn(2, 1, 40, 48, generator=torch.Generator().manual_seed(7))
    calls = []
    real = smallconv.conv3x3

    def counted(*args: object) -> torch.Tensor:
        calls.append(1)
        return real(*args)

    def run() -> tuple[torch.Tensor, list[torch.Tensor]]:
        ext.zero_grad()
        out = ext(images)
        out.square().mean().backward()
        return out.detach(), [p.grad.clone() for p in ext.parameters()]

    state = {k: v.clone() for k, v in ext.state_dict().items()}
    monkeypatch.setattr(smallconv, "conv3x3", counted)
    out_fast, grads_fast = run()
    assert len(calls) == 17  # every 3x3 layer; the 5x5 stride-2 first layer is not one of them
    ext.load_state_dict(state)  # the same BatchNorm running statistics for the second pass
    monkeypatch.setattr(smallconv, "supports", lambda x, conv: False)
    out_ref, grads_ref = run()
    torch.testing.assert_close(out_fast, out_ref, rtol=1e-4, atol=1e-4)
    for a, b in zip(grads_fast, grads_ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-4)


@pytest.mark.skipif(shutil.which(os.environ.get("CC") or "cc") is None, reason="no C compiler")
def test_scalar_build_matches_conv2d(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Without AVX2 + FMA the C file's scalar loops: correct, and reported as not vectorised (so unused)."""
    monkeypatch.setattr(build, "compiler_flags", lambda: ["-O2", "-std=c99", "-fPIC", "-shared"])
    lib = ctypes.CDLL(str(native.build_library("smallconv", tmp_path)))
    assert lib.romni_smallconv_vectorised() == 0
    lib.romni_smallconv_forward.argtypes = [ctypes.c_void_p] * 3 + [ctypes.c_long] * 6 + [ctypes.c_void_p]
    lib.romni_smallconv_weight_grad.argtypes = [ctypes.c_void_p] * 2 + [ctypes.c_long] * 6 + [ctypes.c_void_p]
    n, h, w, d = 2, 6, 11, 2
    x, weight, bias = _channels_last(n, 4, h, w, seed=8), torch.randn(4, 4, 3, 3), torch.randn(4)
    taps = weight.permute(2, 3, 1, 0).contiguous()
    out = torch.empty_like(x)
    lib.romni_smallconv_forward(x.data_ptr(), taps.data_ptr(), bias.data_ptr(), n, h, w, d, 0, n * h, out.data_ptr())
    torch.testing.assert_close(out, F.conv2d(x, weight, bias, 1, d, d), rtol=1e-5, atol=1e-5)
    g = _channels_last(n, 4, h, w, seed=9)
    sums = torch.zeros(9 * 16 + 4, dtype=torch.float64)
    lib.romni_smallconv_weight_grad(x.data_ptr(), g.data_ptr(), n, h, w, d, 0, n * h, sums.data_ptr())
    _, gw, gb = torch.ops.aten.convolution_backward(g, x, weight, [4], [1, 1], [d, d], [d, d], False, [0, 0], 1,
                                                    [False, True, True])
    torch.testing.assert_close(sums[:144].float().view(3, 3, 4, 4).permute(3, 2, 0, 1), gw, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(sums[144:].float(), gb, rtol=1e-5, atol=1e-4)
