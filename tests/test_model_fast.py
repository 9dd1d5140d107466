"""The model's fast paths equal the plain ones: the fused sweep -> volume generation -> correlation (inference and
training, values and gradients), the shared lookup gradients, the Winograd / single-output convs, bf16 mode."""

from __future__ import annotations

import contextlib
import importlib
import json
import math
import os
import subprocess
import sys
from functools import partial
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from conftest import GENERATORS

from romnistereo.accel import fastconv, native
from romnistereo.model import CorrPyramid, RomniStereo
from romnistereo.model.context import sample_depth_linear
from romnistereo.model.generators import OppositeAdaptive
from romnistereo.accel.gradbank import GradientBank
from romnistereo.model.sweep import SweepTable, spherical_sweep


def grids_with_edge_cases(seed: int = 0, h: int = 4, w: int = 16, n: int = 8) -> torch.Tensor:
    """Random grids with points outside the FoV (-2), just outside the image (all corners out but not -2:
    private rows) and on the image border."""
    g = torch.Generator().manual_seed(seed)
    grids = torch.rand(4, h, w, n, 2, generator=g) * 2.4 - 1.3
    grids[torch.rand(4, h, w, n, generator=g) < 0.2] = -2.0
    grids[0, 0, 0, 0] = torch.tensor([1.0, 1.0])
    grids[0, 0, 0, 1] = torch.tensor([-1.0, -1.0])
    return grids.clamp(-2, 1)


def classic_volumes(model: RomniStereo, feats: torch.Tensor, grids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    vols = spherical_sweep(feats, grids)
    ref, tgt = model.volume_gen(vols, grids)
    corr = torch.einsum("bchwn,bchwn->bhwn", ref, tgt) / math.sqrt(ref.shape[1])
    return ref.permute(0, 2, 3, 4, 1), corr


@pytest.mark.parametrize("generator", sorted(GENERATORS))
def test_fused_volumes_equal_the_classic_path(generator: str) -> None:
    torch.manual_seed(0)
    model = RomniStereo(base_channel=3, num_invdepth=16, volume_generator=GENERATORS[generator])
    feats = torch.randn(2, 4, 3, 9, 11)
    grids = grids_with_edge_cases()
    amp = model._autocast_factory(feats.device)
    with torch.no_grad():
        ref_c, corr_c = classic_volumes(model, feats, grids)
        ref_f, corr_f = model._volumes_fast(feats, grids, amp)
    torch.testing.assert_close(ref_f, ref_c, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(corr_f, corr_c, rtol=1e-5, atol=1e-5)
    # Training path (autograd through the gather's sparse backward): same values and gradients.
    feats = feats.requires_grad_()
    ref_c, corr_c = classic_volumes(model, feats, grids)
    g_ref, g_corr = torch.randn_like(ref_c), torch.randn_like(corr_c)
    params = [p for p in model.volume_gen.parameters()]
    grads_c = torch.autograd.grad([ref_c, corr_c], [feats, *params], [g_ref, g_corr])
    ref_f, corr_f = model._volumes_fast(feats, grids, amp)
    torch.testing.assert_close(ref_f, ref_c, rtol=1e-5, atol=1e-5)
    grads_f = torch.autograd.grad([ref_f, corr_f], [feats, *params], [g_ref, g_corr])
    for a, b in zip(grads_f, grads_c):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("recompute", ["none", "light", "cheap", "all"])
@pytest.mark.parametrize("generator", sorted(GENERATORS))
def test_training_with_a_frozen_extractor(generator: str, recompute: str) -> None:
    """A frozen extractor (features that need no gradient) still trains the volume generator and the update block:
    the fused volume pass takes its training form whenever the generator has parameters to learn (also when the
    'all' level recomputes it, and when the other levels checkpoint the extractor)."""
    torch.manual_seed(0)
    model = RomniStereo(base_channel=3, num_invdepth=16, iters=2, volume_generator=GENERATORS[generator],
                        recompute=recompute).train()
    model.encoder.requires_grad_(False)
    preds = model(torch.randn(1, 4, 1, 32, 40), grids_with_edge_cases())
    sum(p.mean() for p in preds).backward()
    assert all(p.grad is None for p in model.encoder.parameters())
    assert model.update_block.gru.convz.weight.grad.abs().sum() > 0
    for p in model.volume_gen.parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all()


@pytest.mark.parametrize("generator", sorted(GENERATORS))
def test_fused_volumes_in_many_chunks(generator: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Chunks of 5 rays (the last one ragged) give the volumes of one pass."""
    import romnistereo.model.romnistereo as model_module

    torch.manual_seed(0)
    model = RomniStereo(base_channel=3, num_invdepth=16, volume_generator=GENERATORS[generator])
    feats, grids = torch.randn(1, 4, 3, 9, 11), grids_with_edge_cases()
    amp = model._autocast_factory(feats.device)
    with torch.no_grad():
        ref_c, corr_c = classic_volumes(model, feats, grids)
        monkeypatch.setattr(model_module, "VOLUME_CHUNK_ELEMENTS", 1)
        monkeypatch.setattr(model_module, "VOLUME_CHUNK_MIN_RAYS", 5)
        model._sweep_tables.clear()
        ref_f, corr_f = model._volumes_fast(feats, grids, amp)
    torch.testing.assert_close(ref_f, ref_c, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(corr_f, corr_c, rtol=1e-5, atol=1e-5)


def test_sweep_table_pieces_and_its_size() -> None:
    """Any piece of points, with its entry range from ``chunk_bounds``, samples what the whole gather does at those
    points; the table stores no per-point weights (they are recomputed from the grids), ~3 bytes per point and
    camera; a wrong entry range is refused."""
    grids = grids_with_edge_cases(h=5, w=12, n=7)
    table = SweepTable(grids, (9, 11))
    feats = torch.randn(9, 11, 6)
    whole = [table.gather(table.feature_table(feats[..., :3].permute(2, 0, 1), cam), cam) for cam in range(4)]
    for bound in table.chunk_bounds(97):  # 420 points: 4 chunks of 97 and a ragged one
        s, e = bound[:2]
        for cam in range(4):
            piece = table.gather(table.feature_table(feats[..., :3].permute(2, 0, 1), cam), cam, s, e,
                                 table.chunk_entries(bound, cam))
            assert torch.equal(piece, whole[cam][s:e])
    # An int32 corner per listed point and a bool per point, and the private rows' coordinates; nothing else.
    listed = sum(int(t.sum()) for t in table.listed)
    private = sum(t.numel() * 4 for t in table.private_coords)
    assert table.nbytes == 4 * listed + 4 * table.points + private
    with pytest.raises(ValueError, match="entries 0:4 are not those of points 0:50"):
        table.gather(whole[0], 0, 0, 50, (0, 4))


@pytest.mark.parametrize(("width", "padded"), [(1, 8), (4, 8), (8, 8), (9, 16), (12, 16), (16, 16), (24, 24)])
def test_gather_tables_are_padded_to_the_fast_widths(width: int, padded: int) -> None:
    """Narrow tables get zero columns up to 8 or 16 (the gather kernel's fast widths); 8 and 16 stay as they are."""
    from romnistereo.model.romnistereo import _pad_width

    table = torch.randn(5, width)
    out = _pad_width(table)
    assert out.shape == (5, padded)
    assert torch.equal(out[:, :width], table) and not out[:, width:].any()


def graph_nodes(t: torch.Tensor, node: str) -> list:
    """The nodes named ``node`` in ``t``'s autograd graph (each once)."""
    todo, seen, found = [t.grad_fn], set(), []
    while todo:
        fn = todo.pop()
        if fn is None or fn in seen:
            continue
        seen.add(fn)
        if type(fn).__name__ == node:
            found.append(fn)
        todo += [f for f, _ in fn.next_functions]
    return found


def _graph_has(t: torch.Tensor, node: str) -> bool:
    """Whether a node named ``node`` is in ``t``'s autograd graph."""
    return bool(graph_nodes(t, node))


@pytest.mark.parametrize("backward", ["native", "torch"])
@pytest.mark.parametrize("grid_embedding", [True, False])
@pytest.mark.parametrize("outputs", ["both", "reference", "correlation"])
def test_fused_training_volumes_in_ragged_chunks(grid_embedding: bool, outputs: str, backward: str,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """The opposite-adaptive training pass (one autograd function, chunks of 100 of the 512 points, the last one
    ragged) gives the classic path's values and gradients, also when only one of its outputs is used; its
    backward pass by the C kernel (``volumes.c``) and in torch ops."""
    import romnistereo.model.generators as generators_module

    monkeypatch.setattr(generators_module, "TRAIN_CHUNK_POINTS", 100)
    monkeypatch.setitem(native.build._state, "enabled", backward == "native")
    if backward == "native" and native.volume_kernels() is None:
        pytest.skip("the C kernels do not build here (no C compiler)")
    torch.manual_seed(0)
    model = RomniStereo(base_channel=3, num_invdepth=16,
                        volume_generator=partial(OppositeAdaptive, grid_embedding=grid_embedding))
    feats = torch.randn(1, 4, 3, 9, 11, requires_grad=True)
    grids = grids_with_edge_cases()
    amp = model._autocast_factory(feats.device)
    params = list(model.volume_gen.parameters())
    results = []
    for fused in (False, True):
        ref, corr = model._volumes_fast(feats, grids, amp) if fused else classic_volumes(model, feats, grids)
        if fused:
            assert _graph_has(ref, "_OppositeVolumesBackward")  # the path under test
        g = torch.Generator().manual_seed(1)
        loss = 0
        if outputs in ("both", "reference"):
            loss = loss + (ref * torch.randn(ref.shape, generator=g)).sum()
        if outputs in ("both", "correlation"):
            loss = loss + (corr * torch.randn(corr.shape, generator=g)).sum()
        grads = torch.autograd.grad(loss, [feats, *params], allow_unused=True, materialize_grads=True)
        results.append((ref.detach(), corr.detach(), grads))
    (ref_c, corr_c, grads_c), (ref_f, corr_f, grads_f) = results
    torch.testing.assert_close(ref_f, ref_c, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(corr_f, corr_c, rtol=1e-5, atol=1e-5)
    for a, b in zip(grads_f, grads_c):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("generator", sorted(GENERATORS))
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_combine_writes_the_reference_into_a_given_buffer(generator: str, dtype: torch.dtype) -> None:
    """``reference_out`` (always float32 in the model) receives the reference, also from bf16 tables."""
    torch.manual_seed(0)
    gen = RomniStereo(base_channel=3, num_invdepth=16, volume_generator=GENERATORS[generator]).volume_gen
    q, n, w = 5, 4, 16
    feats = [torch.randn(20, 3) for _ in range(4)]
    coords = torch.rand(20, 2) * 2 - 1
    rows = torch.randint(0, 20, (q * n,))
    with torch.no_grad():
        gathered = [[t[rows].view(q, n, -1).to(dtype) for t in gen.fisheye_tables(cam, feats[cam], coords)]
                    for cam in range(4)]
        columns = torch.arange(q) * 3 % w
        ref, tgt = gen.combine(gathered, columns, w)
        out = torch.full((q, n, 3), float("nan"))
        ref_o, tgt_o = gen.combine(gathered, columns, w, reference_out=out)
    assert ref_o is out
    tol = 1e-6 if dtype == torch.float32 else 2e-2
    torch.testing.assert_close(out, ref.float(), rtol=tol, atol=tol)
    torch.testing.assert_close(tgt_o, tgt)


def test_sweep_table_cache_follows_the_grid_tensor() -> None:
    model = RomniStereo(base_channel=3, num_invdepth=16)
    grids = grids_with_edge_cases()
    a = model.sweep_table(grids, (9, 11))
    assert model.sweep_table(grids, (9, 11)) is a
    grids.mul_(0.5)  # in place: a new table
    b = model.sweep_table(grids, (9, 11))
    assert b is not a
    assert model.sweep_table(grids.clone(), (9, 11)) is not b
    model.clear_sweep_cache()
    assert model.sweep_table(grids, (9, 11)) is not b
    with pytest.raises(ValueError):
        SweepTable(grids, (1, 11))


@pytest.mark.parametrize("zero_beyond", [True, False])
def test_banked_lookups_give_the_same_gradients(zero_beyond: bool) -> None:
    torch.manual_seed(0)
    storage = torch.randn(2, 3, 7, 6, 5, requires_grad=True)  # [B, h, w, n, C]
    volume = storage.permute(0, 4, 1, 2, 3)
    indices = [torch.rand(2, 1, 3, 7) * 8 - 1 for _ in range(3)]
    plain = [sample_depth_linear(volume, i, zero_beyond) for i in indices]
    bank = GradientBank(storage)
    banked = [sample_depth_linear(volume, i, zero_beyond, bank) for i in indices]
    for a, b in zip(plain, banked):
        torch.testing.assert_close(a, b)
    g1 = torch.autograd.grad(sum((o * o).sum() for o in plain), storage)[0]
    g2 = torch.autograd.grad(sum((o * o).sum() for o in banked), storage)[0]
    torch.testing.assert_close(g1, g2)
    # The correlation pyramid's lookups bank their gradients too.
    corr = torch.randn(1, 2, 3, 16, requires_grad=True)
    pyr = CorrPyramid.from_correlation(corr, num_levels=3, radius=2)
    out = sum((pyr(torch.rand(1, 1, 2, 3) * 20 - 2) ** 2).sum() for _ in range(3))
    (g3,) = torch.autograd.grad(out, corr)
    assert torch.isfinite(g3).all() and g3.abs().sum() > 0


def test_fast_convs_match_torch() -> None:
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
    # Switched off: exactly torch's conv.
    fastconv.set_fast_conv(False)
    try:
        w = torch.randn(64, 16, 3, 3)
        assert torch.equal(fastconv.conv2d(x, w, None, 1), F.conv2d(x, w, None, padding=1))
    finally:
        fastconv.set_fast_conv(True)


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


def test_banked_initial_context_gives_the_same_values_and_gradients() -> None:
    """The adaptive context's first plane read through the bank (training): the same hidden state and context, and
    the same gradients for the volume and the state conv, as the plain read, with lookups banked alongside."""
    from romnistereo.model.context import AdaptiveContext

    torch.manual_seed(0)
    ctx = AdaptiveContext(channels=5, hidden_channels=10).train()
    storage = torch.randn(2, 3, 7, 6, 5, requires_grad=True)  # [B, h, w, n, C]
    volume = storage.permute(0, 4, 1, 2, 3)
    index = torch.rand(2, 1, 3, 7) * 5

    def run(bank: GradientBank | None) -> list[torch.Tensor]:
        hidden, first = ctx.initial(volume, bank=bank) if bank is not None else ctx.initial(volume)
        later = ctx.lookup(volume, index, bank=bank)
        loss = (hidden * hidden).sum() + (first * first).sum() + (later * later).sum()
        return [hidden, first, *torch.autograd.grad(loss, [storage, *ctx.parameters()])]

    plain, banked = run(None), run(GradientBank(storage))
    for a, b in zip(plain, banked):
        torch.testing.assert_close(a, b)
    assert banked[1].is_contiguous()  # NCHW, as the update block's convs want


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
    monkeypatch.setitem(native.build._state, "enabled", transforms == "native")
    if transforms == "native" and native.winograd_kernels() is None:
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


def test_bf16_mode_runs_and_stays_close() -> None:
    torch.manual_seed(0)
    fp32 = RomniStereo(base_channel=4, num_invdepth=16, iters=2).eval()
    bf16 = RomniStereo(base_channel=4, num_invdepth=16, iters=2, precision="bf16").eval()
    bf16.load_state_dict(fp32.state_dict())
    imgs = torch.randn(1, 4, 1, 32, 40)
    grids = grids_with_edge_cases()
    with torch.no_grad(), pytest.warns(RuntimeWarning) if not torch.ops.mkldnn._is_mkldnn_bf16_supported() \
            else contextlib.nullcontext():
        a = fp32(imgs, grids, test_mode=True)
        b = bf16(imgs, grids, test_mode=True)
    assert b.dtype == torch.float32 and torch.isfinite(b).all()
    assert (a - b).abs().mean() < 0.5  # inverse-depth index units, N = 16
    with pytest.raises(ValueError):
        RomniStereo(base_channel=4, precision="fp16")  # type: ignore[arg-type]


def test_checkpointed_updates_give_the_same_gradients_and_statistics() -> None:
    torch.manual_seed(0)
    a = RomniStereo(base_channel=4, num_invdepth=16, iters=2, recompute="none")
    b = RomniStereo(base_channel=4, num_invdepth=16, iters=2, recompute="all")
    b.load_state_dict(a.state_dict())
    imgs, grids = torch.randn(1, 4, 1, 32, 40), grids_with_edge_cases()
    la = sum(p.square().mean() for p in a(imgs, grids))
    lb = sum(p.square().mean() for p in b(imgs, grids))
    torch.testing.assert_close(la, lb)
    la.backward()
    lb.backward()
    for (name, pa), pb in zip(a.named_parameters(), b.parameters()):
        torch.testing.assert_close(pa.grad, pb.grad, rtol=1e-4, atol=1e-5, msg=name)
    # The recomputed extractor does not update the BatchNorm statistics a second time.
    for (name, ba), bb in zip(a.named_buffers(), b.buffers()):
        torch.testing.assert_close(ba, bb, msg=name)


@pytest.fixture
def official_network(monkeypatch: pytest.MonkeyPatch):  # noqa: ANN201
    repo = os.environ.get("ROMNI_REFERENCE_REPO")
    if not repo or not (Path(repo) / "module" / "network.py").is_file():
        pytest.skip("set ROMNI_REFERENCE_REPO to a checkout of HalleyJiang/RomniStereo to compare with it")
    for dep in ("easydict", "scipy", "matplotlib", "yaml"):
        pytest.importorskip(dep)
    before = set(sys.modules)
    monkeypatch.syspath_prepend(repo)
    for name in ("module", "utils"):
        monkeypatch.delitem(sys.modules, name, raising=False)
    yield importlib.import_module("module.network").ROmniStereo
    for name in set(sys.modules) - before:
        if name.split(".")[0] in ("module", "utils"):
            del sys.modules[name]


def test_fast_paths_match_official_at_a_larger_size(official_network: type) -> None:
    """At an update resolution where Winograd and the single-output conv are active (32 x 64 >= MIN_PIXELS),
    the test-mode prediction stays within the model tolerance of the official network."""
    from easydict import EasyDict

    from romnistereo.model import official_to_ours

    torch.manual_seed(0)
    n_full, h, w = 32, 32, 64
    opts = EasyDict(base_channel=4, use_rgb=False, encoder_downsample_twice=False, num_downsample=1, corr_levels=4,
                    corr_radius=4, num_invdepth=n_full, mixed_precision=False, fix_bn=False)
    official = official_network(opts)
    g = torch.Generator().manual_seed(2)
    with torch.no_grad():
        for m in official.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.copy_(torch.rand(m.running_mean.shape, generator=g) - 0.5)
                m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) + 0.5)
        official.update_block.depth_head.conv2.weight.mul_(20.0)
    official.eval()
    ours = RomniStereo(base_channel=4, num_invdepth=n_full, iters=12).eval()
    ours.load_state_dict(official_to_ours(official.state_dict()), strict=True)
    imgs = torch.randn(1, 4, 1, 128, 160, generator=torch.Generator().manual_seed(4))
    grids = grids_with_edge_cases(3, h, w, n_full // 2)
    assert h * w >= fastconv.MIN_PIXELS
    with torch.no_grad():
        expected = official([imgs[:, i] for i in range(4)], list(grids), 12, test_mode=True)
        got = ours(imgs, grids, 12, test_mode=True)
    diff = (got - expected).abs()
    assert diff.mean() <= 1e-4 and diff.max() <= 1e-2, (diff.mean().item(), diff.max().item())


def test_bench_json_layout(tmp_path: Path) -> None:
    """romni-bench's JSON: one entry per case, keyed by its name (tiny case, no timing assertions)."""
    out = tmp_path / "bench.json"
    env = dict(os.environ, ROMNI_CACHE_DIR=str(tmp_path / "cache"))
    proc = subprocess.run([sys.executable, "-m", "romnistereo.apps.bench", "--size", "synthetic", "--cases",
                           "sweep_grid", "--repeats", "1", "--json", str(out)], capture_output=True, text=True,
                          env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    data = json.loads(out.read_text())
    assert list(data) == ["sweep_grid"]
    entry = data["sweep_grid"]
    assert entry["case"] == "sweep_grid" and entry["ours_s"] > 0 and "machine" in entry


def test_bench_compares_with_the_reference_without_warm_up(tmp_path: Path) -> None:
    """With --warmup 0 the first timed runs' outputs are compared (this raised a KeyError before)."""
    repo = os.environ.get("ROMNI_REFERENCE_REPO")
    if not repo or not (Path(repo) / "module" / "network.py").is_file():
        pytest.skip("set ROMNI_REFERENCE_REPO to a checkout of HalleyJiang/RomniStereo to compare with it")
    out = tmp_path / "bench.json"
    env = dict(os.environ, ROMNI_CACHE_DIR=str(tmp_path / "cache"))
    proc = subprocess.run([sys.executable, "-m", "romnistereo.apps.bench", "--size", "synthetic", "--cases",
                           "infer_C4", "--reference-repo", repo, "--repeats", "1", "--warmup", "0", "--no-memory",
                           "--json", str(out)], capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    entry = json.loads(out.read_text())["infer_C4"]
    assert "error" not in entry, entry.get("error")
    assert entry["ratio"] > 0 and 0 <= entry["max_abs_diff"] < 1e-2


def test_bench_case_names_select_precision_and_memory_mode(tmp_path: Path) -> None:
    from romnistereo.apps.bench import _case_parts, load_ours, write_weights

    assert _case_parts("infer_C32_bf16") == ("infer", 32, "bf16", "default")
    assert _case_parts("train_step_C4") == ("train", 4, "fp32", "default")
    assert _case_parts("train_step_C4_cheap") == ("train", 4, "fp32", "cheap")
    assert _case_parts("train_step_C8_lowmem") == ("train", 8, "fp32", "lowmem")
    assert _case_parts("train_step_C4_keepall") == ("train", 4, "fp32", "keepall")
    assert _case_parts("train_step_C4_light") == ("train", 4, "fp32", "light")
    weights = tmp_path / "w.pth"
    write_weights(str(weights), 4, 16, None, 0)
    levels = {m: load_ours(str(weights), "fp32", m).recompute for m in ("default", "light", "cheap", "keepall",
                                                                        "lowmem")}
    assert levels == {"default": "light", "light": "light", "cheap": "cheap", "keepall": "none", "lowmem": "all"}
    with pytest.raises(ValueError, match="memory mode"):
        load_ours(str(weights), "fp32", "tiny")


def test_stage_timer_times_a_training_steps_kernels_and_restores_them() -> None:
    """``romni-bench --stages`` on a training step: the forward stages and, by wall clock, the Winograd kernels of
    both passes, the 1x1 convs' backward and the volume pass's backward; afterwards every wrapped function is the
    original again (the autograd functions' backward stays a staticmethod)."""
    from romnistereo.apps.bench import StageTimer, instrument_ours
    from romnistereo.model import generators

    torch.manual_seed(0)
    model = RomniStereo(base_channel=4, num_invdepth=16, iters=2)
    imgs, grids = torch.randn(1, 4, 1, 64, 80), grids_with_edge_cases(h=32, w=64, n=8)
    originals = (fastconv._nnpack, vars(generators._OppositeVolumes)["backward"])
    timer = StageTimer()
    instrument_ours(timer, model)
    try:
        loss = sum(p.square().mean() for p in model(imgs, grids))
        loss.backward()
    finally:
        timer.restore()
    seconds = timer.seconds
    for label in ("encoder", "update", "kernel.nnpack", "kernel.winograd_weight_grad", "kernel.pointwise_backward",
                  "backward.volumes"):
        assert seconds.get(label, 0) > 0, label
    assert (fastconv._nnpack, vars(generators._OppositeVolumes)["backward"]) == originals
    assert isinstance(vars(generators._OppositeVolumes)["backward"], staticmethod)
