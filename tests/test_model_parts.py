"""The network's components at tiny sizes: shapes, gradients, and each part against a hand computation."""

from __future__ import annotations

import copy
import math

import pytest
import torch
import torch.nn.functional as F
from conftest import GENERATORS
from test_accel_volumes import graph_nodes
from torch import nn

from romnistereo.accel import accelerate, clbatchnorm
from romnistereo.accel.corr import FastCorrPyramid
from romnistereo.model import (
    AdaptiveContext,
    AllWeighting,
    CorrPyramid,
    Interleaving,
    OppositeAdaptive,
    PanoConv2d,
    RomniStereo,
    UnaryExtractor,
    ZeroContext,
    convex_upsample,
    sample_depth_linear,
    sequence_loss,
    spherical_sweep,
)

B, CIN, H_IMG, W_IMG = 1, 1, 32, 40
H, W, N_HALF = 4, 16, 8  # sweep grid: h x w panorama (half resolution), n spheres
N_FULL = 2 * N_HALF


def make_grids(seed: int = 0, h: int = H, w: int = W, n: int = N_HALF) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    grids = torch.rand(4, h, w, n, 2, generator=g) * 2 - 1
    outside = torch.rand(4, h, w, n, generator=g) < 0.2
    grids[outside] = -2.0  # outside the FoV, as the sweep-grid builder marks it
    return grids


def make_images(seed: int = 0, channels: int = CIN) -> torch.Tensor:
    return torch.randn(B, 4, channels, H_IMG, W_IMG, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("context", ["adaptive", "zero"])
@pytest.mark.parametrize("generator", sorted(GENERATORS))
def test_every_combination_trains(generator: str, context: str) -> None:
    torch.manual_seed(0)
    model = RomniStereo(
        base_channel=4, num_invdepth=N_FULL, iters=2, volume_generator=GENERATORS[generator], context=context
    )
    preds = model(make_images(), make_grids())
    assert isinstance(preds, list) and len(preds) == 2
    for p in preds:
        assert p.shape == (B, 1, 2 * H, 2 * W)
        assert torch.isfinite(p).all()
    gt = torch.rand(B, 1, 2 * H, 2 * W) * (N_FULL - 1)
    valid = torch.ones_like(gt, dtype=torch.bool)
    sequence_loss(preds, gt, valid).backward()
    no_grad = [name for name, p in model.named_parameters() if p.requires_grad and (p.grad is None or not p.grad.any())]
    assert no_grad == []
    # Each strategy owns exactly the parameters it should.
    gen_params = sum(p.numel() for p in model.volume_gen.parameters())
    assert (gen_params == 0) == (generator == "interleaving")
    ctx_params = sum(p.numel() for p in model.context.parameters())
    assert (ctx_params == 0) == (context == "zero")


def test_test_mode_returns_clamped_last_and_skips_masks() -> None:
    torch.manual_seed(0)
    model = RomniStereo(base_channel=4, num_invdepth=N_FULL, iters=3).eval()
    calls = []
    model.update_block.mask.register_forward_hook(lambda *_: calls.append(1))
    with torch.no_grad():
        # A large residual head pushes the raw estimate outside [0, N-1], so clamping is visible.
        model.update_block.depth_head.conv2.bias.fill_(50.0)
        out = model(make_images(), make_grids(), test_mode=True)
        train_out = model(make_images(), make_grids(), iters=3)
    assert out.shape == (B, 1, 2 * H, 2 * W)
    assert len(calls) == 1 + 3  # test mode: the last iteration only; then 3 in the list mode
    assert out.min() >= 0 and out.max() <= N_FULL - 1
    assert train_out[-1].max() > N_FULL - 1
    torch.testing.assert_close(out, train_out[-1].clamp(0, N_FULL - 1))


def test_mixed_precision_flag_is_a_noop_on_cpu_and_rgb_and_downsample_twice_run() -> None:
    torch.manual_seed(0)
    a = RomniStereo(base_channel=4, num_invdepth=N_FULL, iters=2).eval()
    b = RomniStereo(base_channel=4, num_invdepth=N_FULL, iters=2, mixed_precision=True).eval()
    b.load_state_dict(a.state_dict())
    with torch.no_grad():
        imgs, grids = make_images(), make_grids()
        assert torch.equal(a(imgs, grids, test_mode=True), b(imgs, grids, test_mode=True))
    rgb = RomniStereo(base_channel=4, num_invdepth=N_FULL, iters=1, use_rgb=True, encoder_downsample_twice=True)
    assert rgb.encoder.layers[0][0].conv.in_channels == 3
    out = rgb(make_images(channels=3), make_grids())
    assert out[0].shape == (B, 1, 2 * H, 2 * W)


def test_grey_extractor_sums_input_channels() -> None:
    torch.manual_seed(0)
    model = RomniStereo(base_channel=4, num_invdepth=N_FULL).eval()
    x3 = torch.randn(2, 3, H_IMG, W_IMG)
    with torch.no_grad():
        torch.testing.assert_close(model.encoder(x3), model.encoder(x3.sum(1, keepdim=True)))
        assert model.encoder(x3).shape == (2, 4, H_IMG // 2, W_IMG // 2)


def test_centred_init_maps_a_constant_input_to_the_bias_and_changes_nothing_else() -> None:
    torch.manual_seed(0)
    default = UnaryExtractor(4)
    torch.manual_seed(0)
    centred = UnaryExtractor(4, centred_init=True)
    last, plain = centred.layers[-1].conv, default.layers[-1].conv
    # The same draw, less its mean per output channel; every other parameter as drawn.
    torch.testing.assert_close(last.weight, plain.weight - plain.weight.mean(dim=(1, 2, 3), keepdim=True))
    assert not torch.allclose(last.weight, plain.weight)
    kernel = f"layers.{len(default.layers) - 1}.conv.weight"
    drawn = dict(centred.named_parameters())
    for name, value in default.named_parameters():
        if name != kernel:
            assert torch.equal(drawn[name], value), name
    # A constant (non-negative) input, as the mean of the residual stream: away from the zero-padded border the
    # centred kernel gives its bias alone, the default one an offset.
    x = torch.full((1, 4, 9, 9), 2.5)
    with torch.no_grad():
        inner = centred.layers[-1](x)[0, :, 4, 4]
        torch.testing.assert_close(inner, last.bias, atol=1e-5, rtol=0)
        assert (default.layers[-1](x)[0, :, 4, 4] - plain.bias).abs().max() > 0.1


def test_freeze_bn() -> None:
    model = RomniStereo(base_channel=4, num_invdepth=N_FULL).train()
    model.freeze_bn()
    bns = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert bns and all(not m.training for m in bns)
    assert model.update_block.training


def test_sweep_matches_5d_dummy_axis_reference() -> None:
    torch.manual_seed(0)
    c, hf, wf = 3, 9, 11
    feats = torch.randn(2, 4, c, hf, wf)
    grids = make_grids(1)
    grids[..., 0] = grids[..., 0] * 1.3  # some points just outside the image too
    ours = spherical_sweep(feats, grids)
    for cam in range(4):
        # The official way: a trilinear grid_sample over a unit dummy axis (coordinate 0).
        grid5 = torch.cat([torch.zeros_like(grids[cam][..., :1]), grids[cam]], dim=-1)
        ref = F.grid_sample(feats[:, cam, ..., None], grid5.expand(2, -1, -1, -1, -1), align_corners=True)
        assert ours[cam].shape == (2, c, H, W, N_HALF)
        torch.testing.assert_close(ours[cam], ref, rtol=1e-5, atol=1e-6)
    # Points marked -2 (outside the FoV) sample zeros.
    outside = (grids[0] == -2).all(-1)
    assert (ours[0][:, :, outside] == 0).all()
    # The flat [B*4, C, Hf, Wf] layout (camera fastest) gives the same.
    flat = spherical_sweep(feats.flatten(0, 1), grids)
    assert all(torch.equal(x, y) for x, y in zip(flat, ours))


def _volumes(c: int = 3, seed: int = 0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(2, c, H, W, N_HALF, generator=g) for _ in range(4)]


def test_interleaving_masks_are_halves_and_quarters() -> None:
    front, right = Interleaving.masks(16)
    assert front.tolist() == [False] * 4 + [True] * 8 + [False] * 4
    assert right.tolist() == [False] * 8 + [True] * 8
    front10, right10 = Interleaving.masks(10)  # w/4 = 2.5 <= col < 7.5; col >= 5
    assert torch.nonzero(front10).flatten().tolist() == [3, 4, 5, 6, 7]
    assert torch.nonzero(right10).flatten().tolist() == [5, 6, 7, 8, 9]
    s_f, s_r, s_b, s_l = vols = _volumes()
    ref, tgt = Interleaving()(vols, make_grids())
    assert torch.equal(ref[:, :, :, 4:12], s_f[:, :, :, 4:12])
    assert torch.equal(ref[:, :, :, :4], s_b[:, :, :, :4]) and torch.equal(ref[:, :, :, 12:], s_b[:, :, :, 12:])
    assert torch.equal(tgt[:, :, :, :8], s_l[:, :, :, :8]) and torch.equal(tgt[:, :, :, 8:], s_r[:, :, :, 8:])


@pytest.mark.parametrize("grid_embedding", [True, False])
def test_opposite_adaptive_weights_and_mlp(grid_embedding: bool) -> None:
    torch.manual_seed(0)
    c = 3
    gen = OppositeAdaptive(c, grid_embedding=grid_embedding)
    assert gen.reference_mapping.linear1.weight.shape == (c, 2 * c + 4 * grid_embedding, 1, 1, 1)
    assert gen.target_mapping.linear2.weight.shape == (1, c, 1, 1, 1)
    vols, grids = _volumes(c), make_grids()
    w_f, w_r = gen.weights(vols, grids)
    assert w_f.shape == w_r.shape == (2, 1, H, W, N_HALF)
    assert (w_f > 0).all() and (w_f < 1).all() and (w_r > 0).all() and (w_r < 1).all()
    # The matmul MLP is the official Conv3d MLP on cat([S_f, S_b, G_f, G_b]).
    parts = [vols[0], vols[2]]
    if grid_embedding:
        parts += [grids[i].permute(3, 0, 1, 2)[None].expand(2, -1, -1, -1, -1) for i in (0, 2)]
    m = gen.reference_mapping
    expected_w = torch.sigmoid(m.linear2(torch.relu(m.linear1(torch.cat(parts, dim=1)))))
    torch.testing.assert_close(w_f, expected_w, rtol=1e-5, atol=1e-6)
    ref, tgt = gen(vols, grids)
    torch.testing.assert_close(ref, w_f * vols[0] + (1 - w_f) * vols[2])
    torch.testing.assert_close(tgt, w_r * vols[1] + (1 - w_r) * vols[3])


@pytest.mark.parametrize("grid_embedding", [True, False])
def test_all_weighting_weights_sum_to_one(grid_embedding: bool) -> None:
    torch.manual_seed(0)
    c = 3
    gen = AllWeighting(c, grid_embedding=grid_embedding)
    assert gen.reference_mapping.linear1.weight.shape == (c, 4 * c + 8 * grid_embedding, 1, 1, 1)
    vols, grids = _volumes(c), make_grids()
    w_ref, w_tgt = gen.weights(vols, grids)
    assert w_ref.shape == (2, 4, H, W, N_HALF)
    torch.testing.assert_close(w_ref.sum(1), torch.ones(2, H, W, N_HALF))
    torch.testing.assert_close(w_tgt.sum(1), torch.ones(2, H, W, N_HALF))
    assert not torch.allclose(w_ref, w_tgt)
    ref, tgt = gen(vols, grids)
    torch.testing.assert_close(ref, sum(w_ref[:, i : i + 1] * vols[i] for i in range(4)))
    torch.testing.assert_close(tgt, sum(w_tgt[:, i : i + 1] * vols[i] for i in range(4)))


def _hand_lookup(corr_line: list[float], index: float, levels: int, radius: int) -> list[float]:
    """Plain-Python pyramid + linear lookup with zeros outside, for one pixel."""
    out = []
    line = list(corr_line)
    for level in range(levels):
        if level > 0:
            line = [(line[2 * i] + line[2 * i + 1]) / 2 for i in range(len(line) // 2)]
        for k in range(-radius, radius + 1):
            x = index / 2**level + k
            x0 = math.floor(x)
            f = x - x0

            def at(i: int) -> float:
                return line[i] if 0 <= i < len(line) else 0.0

            out.append((1 - f) * at(x0) + f * at(x0 + 1))
    return out


def test_corr_lookup_against_hand_computation() -> None:
    torch.manual_seed(0)
    c, h, w, n = 5, 2, 3, 16
    ref = torch.randn(1, c, h, w, n, dtype=torch.float64)
    tgt = torch.randn(1, c, h, w, n, dtype=torch.float64)
    index = torch.tensor([[-1.3, 0.0, 3.25], [7.5, 14.9, 17.0]], dtype=torch.float64).view(1, 1, h, w)
    pyramid = CorrPyramid(ref, tgt, num_levels=4, radius=4)
    out = pyramid(index)
    assert out.shape == (1, 36, h, w)
    corr = (ref * tgt).sum(1) / math.sqrt(c)  # [1, h, w, n]
    for y in range(h):
        for x in range(w):
            expected = _hand_lookup(corr[0, y, x].tolist(), index[0, 0, y, x].item(), 4, 4)
            torch.testing.assert_close(out[0, :, y, x], torch.tensor(expected, dtype=torch.float64))
    # And as the official grid_sample lookup (align_corners=True, zero padding) on the level-1 volume.
    lvl = pyramid.pyramid[1].reshape(h * w, 1, 1, n // 2)
    xs = index.reshape(h * w, 1, 1, 1) / 2 + torch.arange(-4, 5, dtype=torch.float64).view(9, 1)
    grid = torch.cat([2 * xs / (n // 2 - 1) - 1, torch.zeros_like(xs)], dim=-1)
    official = F.grid_sample(lvl, grid, align_corners=True).view(h, w, 9)
    torch.testing.assert_close(out[0, 9:18].permute(1, 2, 0), official)


def test_corr_lookup_gradient_matches_the_grid_sample_lookup() -> None:
    """The lookup's hand-written backward (taps' gradients, one scatter into the shared buffer) gives the gradient
    of the official grid_sample lookup (align_corners=True, zero padding) on every level."""
    torch.manual_seed(0)
    h, w, n, levels, radius = 2, 3, 16, 3, 2
    corr = torch.randn(1, h, w, n, dtype=torch.float64, requires_grad=True)
    index = torch.tensor([[-1.3, 0.0, 3.25], [7.5, 14.9, 17.0]], dtype=torch.float64).view(1, 1, h, w)
    weights = torch.randn(1, levels * (2 * radius + 1), h, w, dtype=torch.float64)
    out = CorrPyramid.from_correlation(corr, num_levels=levels, radius=radius)(index)
    (got,) = torch.autograd.grad((out * weights).sum(), corr)

    samples, level = [], corr
    for lvl in range(levels):
        if lvl > 0:
            level = level[..., : level.shape[-1] // 2 * 2].unflatten(-1, (-1, 2)).mean(-1)
        nl = level.shape[-1]
        xs = index.reshape(h * w, 1, 1, 1) / 2**lvl + torch.arange(-radius, radius + 1, dtype=torch.float64).view(-1, 1)
        grid = torch.cat([2 * xs / (nl - 1) - 1, torch.zeros_like(xs)], dim=-1)
        sampled = F.grid_sample(level.reshape(h * w, 1, 1, nl), grid, align_corners=True)
        samples.append(sampled.view(h, w, -1).permute(2, 0, 1))
    official = torch.cat(samples)[None]
    torch.testing.assert_close(out, official)
    (expected,) = torch.autograd.grad((official * weights).sum(), corr)
    torch.testing.assert_close(got, expected)


def test_fused_batch_norm_relu_matches_batchnorm2d_then_relu() -> None:
    """The channels-last BatchNorm with its ReLU fused (the extractor's training path), then a conv:
    nn.BatchNorm2d + ReLU's values, gradients and statistics."""
    torch.manual_seed(0)
    reference = nn.BatchNorm2d(4)
    with torch.no_grad():
        reference.weight.uniform_(0.5, 1.5)
        reference.bias.normal_()
    ours = copy.deepcopy(reference)
    w = torch.randn(3, 4, 3, 3, requires_grad=True)
    x = torch.randn(2, 4, 9, 13).contiguous(memory_format=torch.channels_last).requires_grad_()
    expected = F.conv2d(F.relu(reference(x)), w, padding=1)
    a = clbatchnorm.batch_norm(x, ours, relu=True)
    got = F.conv2d(a, w, padding=1)
    assert a.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
    g = torch.randn_like(got)
    for a_, e in zip(torch.autograd.grad(got, [x, w, ours.weight, ours.bias], g),
                     torch.autograd.grad(expected, [x, w, reference.weight, reference.bias], g)):
        torch.testing.assert_close(a_, e, rtol=1e-4, atol=1e-4)
    for name in ("running_mean", "running_var", "num_batches_tracked"):
        torch.testing.assert_close(getattr(ours, name), getattr(reference, name))


def test_corr_lookup_keeps_only_the_estimate_for_its_backward_pass() -> None:
    """In training an accelerated lookup keeps the estimate [B, h, w] and the pyramid's per-level constants, not its
    taps ([B, h, w, levels, 2r+2] int64, recomputed in the backward pass)."""
    h, w, n, levels, radius = 3, 4, 16, 4, 4
    corr = torch.randn(1, h, w, n, requires_grad=True)
    index = torch.rand(1, 1, h, w) * n
    out = FastCorrPyramid.from_correlation(corr, num_levels=levels, radius=radius)(index)
    reads = graph_nodes(out, "_ReadBackward")
    assert len(reads) == 1
    kept = [t for t in _leaves(reads[0].args) if isinstance(t, torch.Tensor)]
    assert max(t.numel() for t in kept) == h * w
    assert sum(t.numel() for t in kept) <= h * w + 3 * levels + 2 * radius + 2


def _leaves(args: tuple) -> list:
    """The leaves of nested tuples/lists."""
    out = []
    for a in args:
        out += _leaves(a) if isinstance(a, (tuple, list)) else [a]
    return out


@pytest.mark.parametrize(("shape", "momentum"), [((3, 4, 10, 14), 0.1), ((1, 3, 5, 7), None), ((2, 8, 6, 6), 0.3)])
def test_channels_last_batch_norm_matches_batchnorm2d(shape: tuple[int, ...], momentum: float | None) -> None:
    """The tiled channels-last BatchNorm (extractor, CPU training) gives nn.BatchNorm2d's output, gradients and
    running statistics over two steps, whatever the pixel count (5x7: one pixel a row) and the momentum."""
    torch.manual_seed(0)
    reference = nn.BatchNorm2d(shape[1], momentum=momentum)
    with torch.no_grad():
        reference.weight.uniform_(0.5, 1.5)
        reference.bias.normal_()
    ours = copy.deepcopy(reference)
    for _ in range(2):
        x = (torch.randn(shape) * 3 + 5).contiguous(memory_format=torch.channels_last).requires_grad_()
        assert clbatchnorm.supports(x, ours) and not clbatchnorm.supports(x.detach().contiguous(), ours)
        expected, got = reference(x), clbatchnorm.batch_norm(x, ours)
        assert got.is_contiguous(memory_format=torch.channels_last)
        torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
        g = torch.randn(shape)
        for a, e in zip(torch.autograd.grad(got, [x, ours.weight, ours.bias], g),
                        torch.autograd.grad(expected, [x, reference.weight, reference.bias], g)):
            torch.testing.assert_close(a, e, rtol=1e-4, atol=1e-4)
    for name in ("running_mean", "running_var", "num_batches_tracked"):
        torch.testing.assert_close(getattr(ours, name), getattr(reference, name))


def test_extractor_trains_channels_last_like_nchw() -> None:
    """In training on CPU the extractor runs its few-channel layers channels-last (with the tiled BatchNorm): same
    features, gradients and BatchNorm statistics as the plain NCHW layer loop."""
    torch.manual_seed(0)
    plain = UnaryExtractor(4).train()
    ours = copy.deepcopy(plain)
    accelerate(ours, "auto")
    images = torch.randn(2, 1, 64, 80)
    feats = ours(images)
    assert feats.is_contiguous(memory_format=torch.channels_last)
    x = plain.layers[0](images)
    for i in range(1, 17, 2):
        x = plain.layers[i + 1](plain.layers[i](x), residual=x)
    expected = plain.layers[17](x)
    assert expected.is_contiguous()
    torch.testing.assert_close(feats, expected, rtol=1e-4, atol=1e-4)
    g = torch.randn_like(expected)
    for a, e in zip(torch.autograd.grad(feats, list(ours.parameters()), g),
                    torch.autograd.grad(expected, list(plain.parameters()), g)):
        torch.testing.assert_close(a, e, rtol=1e-3, atol=1e-3)
    for a, e in zip(ours.buffers(), plain.buffers()):
        torch.testing.assert_close(a, e)


def test_convex_upsampling_of_constant_field() -> None:
    torch.manual_seed(0)
    factor, h, w, value = 2, 5, 7, 3.5
    index = torch.full((2, 1, h, w), value)
    mask = torch.randn(2, 9 * factor * factor, h, w)
    up = convex_upsample(index, mask, factor)
    assert up.shape == (2, 1, factor * h, factor * w)
    # Interior: a convex combination of equal values; the border mixes in the zero padding.
    inner = up[:, :, factor:-factor, factor:-factor]
    torch.testing.assert_close(inner, torch.full_like(inner, factor * value))
    assert (up[:, :, 0] < factor * value).all()
    # With the circular seam the left/right borders are interior too.
    up_c = convex_upsample(index, mask, factor, circular_seam=True)
    rows = up_c[:, :, factor:-factor]
    torch.testing.assert_close(rows, torch.full_like(rows, factor * value))
    # All weight on the centre neighbour: exactly factor * value everywhere.
    centre = torch.full((2, 9, factor, factor, h, w), -1e4)
    centre[:, 4] = 1e4
    exact = convex_upsample(index, centre.view(2, -1, h, w), factor)
    torch.testing.assert_close(exact, torch.full_like(up, factor * value))


def test_circular_seam_conv_is_roll_equivariant() -> None:
    torch.manual_seed(0)
    conv = PanoConv2d(3, 4, 3, 1, seam_padding="circular")
    x = torch.randn(1, 3, 6, 10)
    torch.testing.assert_close(conv(torch.roll(x, 3, dims=3)), torch.roll(conv(x), 3, dims=3))
    zero = PanoConv2d(3, 4, 3, 1, seam_padding="zeros")
    zero.load_state_dict(conv.state_dict())
    assert not torch.allclose(zero(torch.roll(x, 3, dims=3)), torch.roll(zero(x), 3, dims=3))
    with pytest.raises(ValueError):
        RomniStereo(base_channel=4, seam_padding="reflect")  # type: ignore[arg-type]


def test_context_lookup_quirk() -> None:
    n = 5
    volume = torch.arange(n, dtype=torch.float32).add(1).view(1, 1, 1, 1, n).expand(1, 2, 1, 6, n).contiguous()
    index = torch.tensor([-0.7, 0.0, 1.25, 3.5, 4.0, 6.2]).view(1, 1, 1, 6)
    quirk = sample_depth_linear(volume, index, zero_beyond_last_plane=True)
    clamped = sample_depth_linear(volume, index, zero_beyond_last_plane=False)
    # plane k holds k+1: below 0 -> plane 0; interior -> linear; at/after the last plane -> 0 or plane n-1.
    assert quirk[0, 0, 0].tolist() == [1.0, 1.0, 2.25, 4.5, 0.0, 0.0]
    assert clamped[0, 1, 0].tolist() == [1.0, 1.0, 2.25, 4.5, 5.0, 5.0]
    ctx = AdaptiveContext(2, 4, zero_beyond_last_plane=True)
    assert torch.equal(ctx.lookup(volume - 3, index), torch.relu(quirk - 3 * (index < n - 1)))


def test_context_initial_states() -> None:
    torch.manual_seed(0)
    volume = torch.randn(2, 3, H, W, N_HALF)
    ctx = AdaptiveContext(3, 6).eval()
    net, inp = ctx.initial(volume)
    assert net.shape == (2, 6, H, W) and torch.equal(inp, torch.relu(volume[..., 0]))
    torch.testing.assert_close(net, torch.tanh(ctx.state_conv.bn(ctx.state_conv.conv(volume[..., 0]))))
    zero = ZeroContext(3, 6)
    net0, inp0 = zero.initial(volume)
    assert net0.shape == (2, 6, H, W) and not net0.any() and inp0.shape == (2, 3, H, W) and not inp0.any()
    assert not zero.lookup(volume, torch.ones(2, 1, H, W)).any()


def test_sequence_loss_weights_and_empty_mask() -> None:
    gt = torch.zeros(1, 1, 2, 2)
    valid = torch.tensor([[[[True, True], [False, True]]]])
    preds = [torch.full((1, 1, 2, 2), float(i + 1), requires_grad=True) for i in range(3)]
    gt_noisy = gt.clone()
    gt_noisy[0, 0, 1, 0] = float("nan")  # not valid: must not matter, not even for the gradient
    loss = sequence_loss(preds, gt_noisy, valid)
    g = 0.9 ** (15 / 3)
    assert loss.item() == pytest.approx(g**2 * 1 + g * 2 + 3, rel=1e-6)
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in preds)
    assert preds[2].grad[0, 0, 1, 0] == 0 and preds[2].grad[0, 0, 0, 0] == pytest.approx(1 / 3)
    # [B, H, W] gt/valid are accepted.
    assert sequence_loss(preds, gt[:, 0], valid[:, 0]).item() == pytest.approx(loss.item())
    empty = sequence_loss(preds, gt, torch.zeros_like(valid))
    assert empty.item() == 0.0 and empty.requires_grad
    empty.backward()
