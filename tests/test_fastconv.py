"""romnistereo.accel.fastconv: its Winograd, im2col and pointwise convs equal F.conv2d (values, all gradients)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from romnistereo.accel import fastconv, native


def test_fast_convs_match_torch(monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(0)
    x = torch.randn(1, 16, 48, 64, requires_grad=True)  # 3072 px >= MIN_PIXELS
    for cout, pad in ((64, (1, 1)), (64, (1, 0)), (1, (1, 1))):
        w = torch.randn(cout, 16, 3, 3, requires_grad=True)
        b = torch.randn(cout, requires_grad=True)
        y = fastconv.conv2d(x, w, b, pad)
        ref = F.conv2d(x, w, b, padding=pad)
        scale = ref.abs().max()
        torch.testing.assert_close(y / scale, ref / scale, rtol=0, atol=5e-5)
        g = torch.randn_like(ref)
        got = torch.autograd.grad(y, [x, w, b], g)
        exp = torch.autograd.grad(ref, [x, w, b], g)
        for a, e in zip(got, exp):
            torch.testing.assert_close(a / e.abs().max(), e / e.abs().max(), rtol=0, atol=5e-5)
    # Without NNPACK (absent, or a torch outside the tested versions): exactly torch's conv.
    monkeypatch.setitem(fastconv._state, "ready", False)
    w = torch.randn(64, 16, 3, 3)
    assert torch.equal(fastconv.conv2d(x, w, None, 1), F.conv2d(x, w, None, padding=1))


@pytest.mark.parametrize("batch", [1, 2])
@pytest.mark.parametrize(("cin", "cout", "k", "bias"), [(1, 64, 7, True), (1, 32, 3, False), (1, 8, 5, True)])
def test_single_input_convs_match_torch(batch: int, cin: int, cout: int, k: int, bias: bool) -> None:
    """fastconv.conv2d's one-input-channel convs (im2col weight gradient): values and all gradients equal
    F.conv2d's, whatever the kernel size and with or without a bias (the 3x3 one would otherwise be Winograd)."""
    torch.manual_seed(0)
    x = torch.randn(batch, cin, 40, 64, requires_grad=True)  # 2560 px >= MIN_PIXELS
    w = torch.randn(cout, cin, k, k, requires_grad=True)
    b = torch.randn(cout, requires_grad=True) if bias else None
    inputs = [x, w] + ([b] if bias else [])
    y = fastconv.conv2d(x, w, b, k // 2)
    assert type(y.grad_fn).__name__ == "_SingleInputConvBackward"  # the path under test, not F.conv2d itself
    ref = F.conv2d(x, w, b, padding=k // 2)
    torch.testing.assert_close(y, ref, rtol=1e-5, atol=1e-4)
    g = torch.randn_like(ref)
    for a, e in zip(torch.autograd.grad(y, inputs, g), torch.autograd.grad(ref, inputs, g)):
        torch.testing.assert_close(a, e, rtol=1e-4, atol=1e-3)
    # The weight gradient alone (the motion encoder's estimate input needs none).
    xd = x.detach()
    got = torch.autograd.grad(fastconv.conv2d(xd, w, b, k // 2), [w], g)[0]
    torch.testing.assert_close(got, torch.autograd.grad(F.conv2d(xd, w, b, padding=k // 2), [w], g)[0],
                               rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("batch", [1, 2])
@pytest.mark.parametrize(("cin", "cout", "bias", "x_grad"), [(128, 36, True, True), (36, 64, True, False),
                                                             (16, 9, False, True)])
def test_pointwise_convs_match_torch(batch: int, cin: int, cout: int, bias: bool, x_grad: bool) -> None:
    """1x1 convs in training (the mask head's, the motion encoder's first, the residual head's taps): the backward
    as matrix products, values and all gradients equal F.conv2d's."""
    torch.manual_seed(0)
    x = torch.randn(batch, cin, 40, 64, requires_grad=x_grad)
    w = torch.randn(cout, cin, 1, 1, requires_grad=True)
    b = torch.randn(cout, requires_grad=True) if bias else None
    inputs = ([x] if x_grad else []) + [w] + ([b] if bias else [])
    y = fastconv.conv2d(x, w, b, 0)
    assert type(y.grad_fn).__name__ == "_PointwiseConvBackward"
    ref = F.conv2d(x, w, b)
    torch.testing.assert_close(y, ref, rtol=1e-5, atol=1e-4)
    g = torch.randn_like(ref)
    for a, e in zip(torch.autograd.grad(y, inputs, g), torch.autograd.grad(ref, inputs, g)):
        torch.testing.assert_close(a, e, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize(("k", "stride", "size"), [(5, 2, (48, 64)), (5, 2, (47, 63)), (3, 3, (50, 61))])
def test_strided_single_input_convs_match_torch(k: int, stride: int, size: tuple[int, int]) -> None:
    """The extractor's first layer (grey input, 5x5, stride 2) takes the im2col weight gradient too, odd sizes
    included: values and weight / bias / input gradients equal F.conv2d's."""
    torch.manual_seed(0)
    x = torch.randn(2, 1, *size, requires_grad=True)
    w = torch.randn(4, 1, k, k, requires_grad=True)
    b = torch.randn(4, requires_grad=True)
    y = fastconv.conv2d(x, w, b, k // 2, stride)
    assert type(y.grad_fn).__name__ == "_SingleInputConvBackward"
    ref = F.conv2d(x, w, b, stride, k // 2)
    torch.testing.assert_close(y, ref, rtol=1e-5, atol=1e-4)
    g = torch.randn_like(ref)
    for a, e in zip(torch.autograd.grad(y, [x, w, b], g), torch.autograd.grad(ref, [x, w, b], g)):
        torch.testing.assert_close(a, e, rtol=1e-4, atol=1e-3)
    with torch.no_grad():  # inference: torch's own conv
        assert torch.equal(fastconv.conv2d(x, w, b, k // 2, stride), F.conv2d(x, w, b, stride, k // 2))


@pytest.mark.parametrize("transforms", ["native", "torch"])
@pytest.mark.parametrize("pad", [(1, 1), (1, 0), (0, 2)])
@pytest.mark.parametrize("tile_rows", [1, 2, 4])
def test_winograd_weight_gradient_matches_the_direct_one(pad: tuple[int, int], tile_rows: int, transforms: str,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """Batch 2, sizes that are no multiple of the 6x6 tiles, asymmetric padding, the 3 tile rows in chunks of 1, 2
    (the last one ragged) and 4, the tile transforms in C and in torch ops: against a float64 reference."""
    monkeypatch.setattr(fastconv, "WINOGRAD_WGRAD_TILE_ROWS", tile_rows)
    if transforms == "torch":  # as without a C compiler: the torch-op transforms, after one warning
        monkeypatch.setattr(native.build, "_loaded", {})
        monkeypatch.setattr(native.build, "_failures", {})
        monkeypatch.setattr(native.build, "default_compiler", lambda: "/nonexistent/cc")
        with pytest.warns(RuntimeWarning, match="winograd"):
            assert not native.winograd_available()
    elif not native.winograd_available():
        pytest.skip("the C kernels do not build here (no C compiler)")
    torch.manual_seed(0)
    x = torch.randn(2, 48, 13, 29)
    ho, wo = 13 + 2 * pad[0] - 2, 29 + 2 * pad[1] - 2
    grad = torch.randn(2, 50, ho, wo)
    exp = torch.ops.aten.convolution_backward(
        grad.double(), x.double(), torch.zeros(50, 48, 3, 3, dtype=torch.float64), None, [1, 1], list(pad), [1, 1],
        False, [0, 0], 1, [False, True, False])[1]
    got = fastconv.winograd_weight_grad(x, grad, pad)
    assert got.shape == (50, 48, 3, 3) and got.dtype == torch.float32 and got.is_contiguous()
    scale = exp.abs().max()
    torch.testing.assert_close(got.double() / scale, exp / scale, rtol=0, atol=5e-5)


def test_winograd_conv_takes_the_winograd_weight_gradient(monkeypatch: pytest.MonkeyPatch) -> None:
    """A conv with >= WINOGRAD_WGRAD_MIN_CHANNELS channels each way gets its weight gradient from the Winograd
    product, equal to torch's; a narrower one does not call it."""
    if not fastconv.winograd_enabled():
        pytest.skip("NNPACK unavailable")
    calls = []
    real = fastconv.winograd_weight_grad
    monkeypatch.setattr(fastconv, "winograd_weight_grad", lambda *a: calls.append(a[0].shape) or real(*a))
    torch.manual_seed(0)
    for cin, expect_calls in ((48, 1), (16, 0)):
        calls.clear()
        x = torch.randn(1, cin, 48, 64, requires_grad=True)
        w = torch.randn(48, cin, 3, 3, requires_grad=True)
        b = torch.randn(48, requires_grad=True)
        g = torch.randn(1, 48, 48, 64)
        got = torch.autograd.grad(fastconv.conv2d(x, w, b, 1), [x, w, b], g)
        exp = torch.autograd.grad(F.conv2d(x, w, b, padding=1), [x, w, b], g)
        assert len(calls) == expect_calls
        for a, e in zip(got, exp):
            torch.testing.assert_close(a / e.abs().max(), e / e.abs().max(), rtol=0, atol=5e-5)
