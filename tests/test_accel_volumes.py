"""The fused cost volume of romnistereo.accel.volumes in detail: its sweep tables, chunked inference and training
passes, the opposite-adaptive training pass and its C backward, the banked lookups; bf16 and checkpointed models."""

from __future__ import annotations

import contextlib
import math
import importlib
import os
import sys
from functools import partial
from pathlib import Path

import pytest
import torch
from conftest import GENERATORS

import romnistereo.accel.volumes as volumes_module
from romnistereo.accel import accelerate
from romnistereo.accel.corr import FastCorrPyramid
from romnistereo.accel.native import ops
from romnistereo.accel.recompute import recompute as set_recompute
from romnistereo.accel.sweep_table import SweepTable
from romnistereo.accel.volumes import FUSED_FORMS, FusedCostVolume, _pad_width
from romnistereo.model import RomniStereo
from romnistereo.model.generators import OppositeAdaptive
from romnistereo.model.sweep import spherical_sweep


def grids_with_edge_cases(seed: int = 0, h: int = 4, w: int = 16, n: int = 8) -> torch.Tensor:
    """Random grids with points outside the FoV (-2), just outside the image (all corners out but not -2:
    private rows) and on the image border."""
    g = torch.Generator().manual_seed(seed)
    grids = torch.rand(4, h, w, n, 2, generator=g) * 2.4 - 1.3
    grids[torch.rand(4, h, w, n, generator=g) < 0.2] = -2.0
    grids[0, 0, 0, 0] = torch.tensor([1.0, 1.0])
    grids[0, 0, 0, 1] = torch.tensor([-1.0, -1.0])
    return grids.clamp(-2, 1)


def fused_volumes(model: RomniStereo, feats: torch.Tensor, grids: torch.Tensor,
                  cost_volume: FusedCostVolume | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The fused pass, its reference volume as its channels-last storage [B, h, w, n, C]."""
    ref, corr = (cost_volume or FusedCostVolume())(feats, grids, model.volume_gen)
    return ref.permute(0, 2, 3, 4, 1), corr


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
    with torch.no_grad():
        ref_c, corr_c = classic_volumes(model, feats, grids)
        ref_f, corr_f = fused_volumes(model, feats, grids)
    torch.testing.assert_close(ref_f, ref_c, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(corr_f, corr_c, rtol=1e-5, atol=1e-5)
    # Training path (autograd through the gather's sparse backward): same values and gradients.
    feats = feats.requires_grad_()
    ref_c, corr_c = classic_volumes(model, feats, grids)
    g_ref, g_corr = torch.randn_like(ref_c), torch.randn_like(corr_c)
    params = [p for p in model.volume_gen.parameters()]
    grads_c = torch.autograd.grad([ref_c, corr_c], [feats, *params], [g_ref, g_corr])
    ref_f, corr_f = fused_volumes(model, feats, grids)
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
    model = set_recompute(RomniStereo(base_channel=3, num_invdepth=16, iters=2,
                                      volume_generator=GENERATORS[generator]), recompute).train()
    assert "cost_volume.fused" in accelerate(model, "auto")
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
    torch.manual_seed(0)
    model = RomniStereo(base_channel=3, num_invdepth=16, volume_generator=GENERATORS[generator])
    feats, grids = torch.randn(1, 4, 3, 9, 11), grids_with_edge_cases()
    with torch.no_grad():
        ref_c, corr_c = classic_volumes(model, feats, grids)
        monkeypatch.setattr(volumes_module, "VOLUME_CHUNK_ELEMENTS", 1)
        monkeypatch.setattr(volumes_module, "VOLUME_CHUNK_MIN_RAYS", 5)
        ref_f, corr_f = fused_volumes(model, feats, grids)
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
    monkeypatch.setattr(volumes_module, "TRAIN_CHUNK_POINTS", 100)
    if backward == "native" and not ops.blend_available(3):
        pytest.skip("the C kernels do not build here (no C compiler)")
    if backward == "torch":
        monkeypatch.setattr(ops, "blend_available", lambda channels: False)
    torch.manual_seed(0)
    model = RomniStereo(base_channel=3, num_invdepth=16,
                        volume_generator=partial(OppositeAdaptive, grid_embedding=grid_embedding))
    feats = torch.randn(1, 4, 3, 9, 11, requires_grad=True)
    grids = grids_with_edge_cases()
    params = list(model.volume_gen.parameters())
    results = []
    for fused in (False, True):
        ref, corr = fused_volumes(model, feats, grids) if fused else classic_volumes(model, feats, grids)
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
    form = FUSED_FORMS[type(gen)]
    q, n, w = 5, 4, 16
    feats = [torch.randn(20, 3) for _ in range(4)]
    coords = torch.rand(20, 2) * 2 - 1
    rows = torch.randint(0, 20, (q * n,))
    with torch.no_grad():
        gathered = [[t[rows].view(q, n, -1).to(dtype) for t in form.fisheye_tables(gen, cam, feats[cam], coords)]
                    for cam in range(4)]
        columns = torch.arange(q) * 3 % w
        ref, tgt = form.combine(gen, gathered, columns, w)
        out = torch.full((q, n, 3), float("nan"))
        ref_o, tgt_o = form.combine(gen, gathered, columns, w, reference_out=out)
    assert ref_o is out
    tol = 1e-6 if dtype == torch.float32 else 2e-2
    torch.testing.assert_close(out, ref.float(), rtol=tol, atol=tol)
    torch.testing.assert_close(tgt_o, tgt)


def test_sweep_table_cache_follows_the_grid_tensor() -> None:
    model = FusedCostVolume()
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


@pytest.mark.parametrize("native", [True, False])
def test_banked_pyramid_lookups_give_the_same_gradients(native: bool) -> None:
    """The correlation pyramid's lookups share one gradient buffer (and run in C where built): the values and the
    gradient of the correlation equal the reference pyramid's."""
    from romnistereo.model import CorrPyramid

    if native and not ops.corr_available():
        pytest.skip("the C kernels do not build here (no C compiler)")
    torch.manual_seed(0)
    corr = torch.randn(1, 2, 3, 16, requires_grad=True)
    indices = [torch.rand(1, 1, 2, 3) * 20 - 2 for _ in range(3)]
    grads = []
    for pyr in (CorrPyramid.from_correlation(corr, num_levels=3, radius=2),
                FastCorrPyramid.from_correlation(corr, num_levels=3, radius=2, native=native)):
        outs = [pyr(i) for i in indices]
        grads.append((outs, torch.autograd.grad(sum((o * o).sum() for o in outs), corr)[0]))
    for a, b in zip(grads[0][0], grads[1][0]):
        torch.testing.assert_close(b, a)
    torch.testing.assert_close(grads[1][1], grads[0][1])
    assert grads[0][1].abs().sum() > 0


def test_bf16_mode_runs_and_stays_close() -> None:
    torch.manual_seed(0)
    fp32 = RomniStereo(base_channel=4, num_invdepth=16, iters=2).eval()
    bf16 = RomniStereo(base_channel=4, num_invdepth=16, iters=2, precision="bf16").eval()
    bf16.load_state_dict(fp32.state_dict())
    imgs = torch.randn(1, 4, 1, 32, 40)
    grids = grids_with_edge_cases()
    from romnistereo.accel import native_bf16_cpu

    accelerate(fp32, "auto")
    with pytest.warns(RuntimeWarning, match="bf16") if not native_bf16_cpu() else contextlib.nullcontext():
        accelerate(bf16, "auto")
    with torch.no_grad():
        a = fp32(imgs, grids, test_mode=True)
        b = bf16(imgs, grids, test_mode=True)
    assert b.dtype == torch.float32 and torch.isfinite(b).all()
    assert (a - b).abs().mean() < 0.5  # inverse-depth index units, N = 16
    with pytest.raises(ValueError):
        RomniStereo(base_channel=4, precision="fp16")  # type: ignore[arg-type]


def test_checkpointed_updates_give_the_same_gradients_and_statistics() -> None:
    torch.manual_seed(0)
    a = RomniStereo(base_channel=4, num_invdepth=16, iters=2)
    b = set_recompute(RomniStereo(base_channel=4, num_invdepth=16, iters=2), "all")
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


@pytest.mark.parametrize("backend", ["auto", "reference"])
def test_backends_match_official_at_a_larger_size(official_network: type, backend: str) -> None:
    """At an update resolution where Winograd and the single-output conv are active (32 x 64 >= MIN_PIXELS),
    the test-mode prediction of either backend stays within the model tolerance of the official network."""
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
    accelerate(ours, backend)
    imgs = torch.randn(1, 4, 1, 128, 160, generator=torch.Generator().manual_seed(4))
    grids = grids_with_edge_cases(3, h, w, n_full // 2)
    from romnistereo.accel import fastconv

    assert h * w >= fastconv.MIN_PIXELS
    with torch.no_grad():
        expected = official([imgs[:, i] for i in range(4)], list(grids), 12, test_mode=True)
        got = ours(imgs, grids, 12, test_mode=True)
    diff = (got - expected).abs()
    assert diff.mean() <= 1e-4 and diff.max() <= 1e-2, (diff.mean().item(), diff.max().item())
