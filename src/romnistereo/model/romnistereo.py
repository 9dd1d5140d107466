"""The RomniStereo network: extractor -> spherical sweep -> volume generator -> corr pyramid + context
-> M x (lookup -> ConvGRU update -> residual) -> convex upsampling.

Units. The sweep grids sample n = N / 2^num_downsample spheres (every 2^num_downsample-th of the N
inverse depths) at 1/2^num_downsample of the panorama resolution. The recurrent estimate lives on that
grid in *half-sweep* units (plane k of the n planes); convex upsampling multiplies it by
factor = 2^num_downsample, so every returned prediction is an inverse-depth index in units of the full
N-sample sweep (0..N-1), at full resolution, exactly as the official code.
"""

from __future__ import annotations

import contextlib
import math
import warnings
from collections import OrderedDict
from collections.abc import Callable
from typing import Literal

import torch
import torch.utils.checkpoint
from torch import Tensor, nn

from romnistereo.model.context import AdaptiveContext, ContextModule, ZeroContext
from romnistereo.model.corr import CorrPyramid
from romnistereo.model.extractor import UnaryExtractor
from romnistereo.model.generators import OppositeAdaptive, VolumeGenerator
from romnistereo.accel.gradbank import GradientBank
from romnistereo.model.sweep import NUM_CAMERAS, SweepTable, spherical_sweep, sweep_gather
from romnistereo.model.update import SeamPadding, UpdateBlock
from romnistereo.model.upsample import convex_upsample

VolumeGeneratorSpec = VolumeGenerator | Callable[..., VolumeGenerator] | None
ContextSpec = Literal["adaptive", "zero"] | ContextModule | Callable[..., ContextModule]
Precision = Literal["fp32", "bf16"]
PRECISIONS = ("fp32", "bf16")
Recompute = Literal["none", "light", "cheap", "all"]
#: Training-memory levels of ``RomniStereo(recompute=...)``, keeping the most first.
RECOMPUTE_LEVELS = ("none", "light", "cheap", "all")
#: Values (points x channels) per chunk of the fused sweep -> volume generation -> correlation pass
#: (inference): large enough that per-op overheads vanish (measured best at 2^18-2^20), small enough that the
#: chunk temporaries (the four gathered tables, the generator's intermediates) stay a few MB.
VOLUME_CHUNK_ELEMENTS = 1 << 19
#: ... but at least this many rays per chunk: each chunk costs ~25 small ops per camera, which at C = 32 (170 rays
#: a chunk of 2^19) took ~15 % of the pass (paper size: 1.50 -> 1.30 s with 512 rays).
VOLUME_CHUNK_MIN_RAYS = 512
#: Sweep tables kept per model (one per calibration / grid tensor).
MAX_SWEEP_TABLES = 4


def _autocast(enabled: bool, device: torch.device) -> contextlib.AbstractContextManager:
    """CUDA fp16 autocast where the official code uses it; a no-op elsewhere.

    The official code uses ``torch.cuda.amp.autocast``, which does nothing on CPU; keeping that makes a
    checkpoint trained with mixed precision give the same (fp32) results on CPU.
    """
    if enabled and device.type == "cuda":
        return torch.autocast(device_type="cuda", dtype=torch.float16)
    return contextlib.nullcontext()


def _recompute_level(recompute: str, checkpoint_updates: bool | None, recompute_cheap: bool | None) -> str:
    """The ``recompute`` level, from the deprecated booleans where one is given (configs written before it)."""
    for name, flag in (("checkpoint_updates", checkpoint_updates), ("recompute_cheap", recompute_cheap)):
        if flag is not None and not isinstance(flag, bool):
            raise TypeError(f"{name} must be true or false (config key model.{name}), got {flag!r}")
    if checkpoint_updates is not None or recompute_cheap is not None:
        recompute = "all" if checkpoint_updates else "cheap" if recompute_cheap else "none"
        warnings.warn(f"model.checkpoint_updates and model.recompute_cheap are deprecated: use model.recompute="
                      f"{recompute} instead (one of {', '.join(RECOMPUTE_LEVELS)})", DeprecationWarning, stacklevel=3)
    if recompute not in RECOMPUTE_LEVELS:
        raise ValueError(f"recompute (config key model.recompute) must be one of {', '.join(RECOMPUTE_LEVELS)}, "
                         f"got {recompute!r}")
    return recompute


class RomniStereo(nn.Module):
    """Recurrent omnidirectional stereo network.

    Args:
        base_channel: C, channels of the extractor, volumes and context (4, 8, 32, 64 in the paper);
            the GRU hidden state has 2C channels.
        use_rgb: the images have 3 channels (else grey: input channels are summed to one).
        encoder_downsample_twice: the extractor outputs 1/4 instead of 1/2 resolution features.
        num_downsample: the estimate is at 1/2^num_downsample of the output resolution (1).
        num_invdepth: N, inverse-depth samples of the full sweep; test-mode output is clamped to [0, N-1].
        corr_levels: correlation pyramid levels (4).
        corr_radius: correlation lookup radius (4).
        iters: default number of recurrent iterations (12).
        mixed_precision: CUDA fp16 autocast in the extractor, volume generator, context init and update
            block as the official code; no effect on other devices.
        volume_generator: a :class:`VolumeGenerator`, or a factory called as ``factory(channels=C)``
            (e.g. a Hydra ``_partial_``); None = OppositeAdaptive with grid embedding (official).
        context: 'adaptive' | 'zero', a :class:`ContextModule`, or a factory called as
            ``factory(channels=C, hidden_channels=2C, zero_beyond_last_plane=...)``.
        zero_beyond_last_plane: for the adaptive context, reproduce the official lookup that returns zeros
            at/after the last plane (True, as the paper's weights were trained), else clamped
            interpolation. Only used when the context is built here (string or factory).
        seam_padding: 'zeros' (official) or 'circular' padding of the panorama's left/right seam in the
            update block's convs and the convex upsampling.
        precision: 'fp32' (default) or 'bf16': autocast to bfloat16 (CPU or CUDA) for the convs and MLP matmuls
            of the extractor, volume generator, context and update block, while the sweep's sampling weights, the
            blending weights, the correlation and its normalisation, the lookups and the recurrent estimate (the
            depth accumulator) and the upsampling stay float32. Fast only where the hardware has bf16 units
            (CUDA, or a CPU with AVX512-BF16/AMX); elsewhere oneDNN emulates it slowly and a warning says so.
            Takes precedence over ``mixed_precision``.
        recompute: what a training step recomputes in its backward pass instead of keeping (the memory / time
            trade-off; the gradients and BatchNorm statistics are bit for bit the same at every level):
            'none' keeps every activation; 'light' (default) recomputes the whole extractor
            (``torch.utils.checkpoint``; its BatchNorm statistics are still updated once a step), the update
            block's input concatenation and its motion encoder's first layers (36 -> 64 1x1, 1 -> 64 7x7;
            :mod:`romnistereo.model.recompute`); 'cheap' also the hidden layers of the residual and mask heads
            (8 -> 128 3x3); 'all' each recurrent iteration's update block, the volume stage and the extractor.
            Paper size, C = 4, peak memory against the official code's: none 0.75x, light 0.56x, cheap 0.49x,
            all 0.45x; the time a step takes: light and cheap ~3 % more than none (paired A/B), all ~30 % more
            (BENCHMARKS.md, session 10).
        checkpoint_updates, recompute_cheap: deprecated booleans (configs before ``recompute``): when given,
            they set ``recompute`` to 'all' (``checkpoint_updates``), else 'cheap' or 'none'
            (``recompute_cheap``), as they meant.

    Implementation notes (see BENCHMARKS.md for the measurements): for volume generators with a channels-last
    form (all three built-in ones) the sweep is a precomputed bilinear gather (:class:`SweepTable`, cached per
    grid tensor, see :meth:`clear_sweep_cache`) that yields channels-last volumes; in inference the sweep, the
    volume generation and the correlation run fused in small chunks, so the four spherical volumes and the
    target volume are never stored, and so they do in training for generators with a fused training form
    (:meth:`VolumeGenerator.training_volumes`: opposite adaptive weighting); the update block's 3x3 convs use
    Winograd (NNPACK) on CPU (:mod:`romnistereo.accel.fastconv`).
    """

    def __init__(
        self,
        base_channel: int = 4,
        use_rgb: bool = False,
        encoder_downsample_twice: bool = False,
        num_downsample: int = 1,
        num_invdepth: int = 192,
        corr_levels: int = 4,
        corr_radius: int = 4,
        iters: int = 12,
        mixed_precision: bool = False,
        volume_generator: VolumeGeneratorSpec = None,
        context: ContextSpec = "adaptive",
        zero_beyond_last_plane: bool = True,
        seam_padding: SeamPadding = "zeros",
        precision: Precision = "fp32",
        recompute: Recompute = "light",
        checkpoint_updates: bool | None = None,
        recompute_cheap: bool | None = None,
    ) -> None:
        super().__init__()
        if seam_padding not in ("zeros", "circular"):
            raise ValueError(f"seam_padding must be 'zeros' or 'circular', got {seam_padding!r}")
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        self.precision = precision
        self.recompute = _recompute_level(recompute, checkpoint_updates, recompute_cheap)
        self._sweep_tables: OrderedDict[tuple, tuple[Tensor, int, SweepTable]] = OrderedDict()
        self._warned_bf16 = False
        self.base_channel = base_channel
        self.use_rgb = use_rgb
        self.encoder_downsample_twice = encoder_downsample_twice
        self.num_downsample = num_downsample
        self.num_invdepth = num_invdepth
        self.corr_levels = corr_levels
        self.corr_radius = corr_radius
        self.iters = iters
        self.mixed_precision = mixed_precision
        self.seam_padding = seam_padding
        hidden = 2 * base_channel

        self.encoder = UnaryExtractor(base_channel, use_rgb, encoder_downsample_twice)
        if volume_generator is None:
            volume_generator = OppositeAdaptive(base_channel, grid_embedding=True)
        elif not isinstance(volume_generator, nn.Module):
            volume_generator = volume_generator(channels=base_channel)
        if not isinstance(volume_generator, VolumeGenerator):
            raise TypeError(f"volume_generator must build a VolumeGenerator, got {type(volume_generator)}")
        self.volume_gen = volume_generator
        self.context = self._build_context(context, base_channel, hidden, zero_beyond_last_plane)
        self.update_block = UpdateBlock(
            hidden_dim=hidden,
            context_dim=base_channel,
            corr_planes=corr_levels * (2 * corr_radius + 1),
            num_downsample=num_downsample,
            seam_padding=seam_padding,
        )

    @staticmethod
    def _build_context(spec: ContextSpec, channels: int, hidden: int, zero_beyond_last_plane: bool) -> ContextModule:
        if isinstance(spec, str):
            classes: dict[str, type[ContextModule]] = {"adaptive": AdaptiveContext, "zero": ZeroContext}
            if spec not in classes:
                raise ValueError(f"context must be one of {sorted(classes)}, got {spec!r}")
            spec = classes[spec]
        if not isinstance(spec, nn.Module):
            spec = spec(channels=channels, hidden_channels=hidden, zero_beyond_last_plane=zero_beyond_last_plane)
        if not isinstance(spec, ContextModule):
            raise TypeError(f"context must build a ContextModule, got {type(spec)}")
        return spec

    def freeze_bn(self) -> None:
        """Put every BatchNorm2d in eval mode (running statistics frozen). A later ``train()`` undoes it."""
        for m in self.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.eval()

    def forward(
        self, imgs: Tensor, grids: Tensor, iters: int | None = None, test_mode: bool = False
    ) -> list[Tensor] | Tensor:
        """Estimate the panorama's inverse-depth index.

        Args:
            imgs: [B, 4, Cin, H, W] fisheye images, cameras front, right, back, left (cam1..cam4),
                normalised by the data pipeline.
            grids: [4, h, w, n, 2] float sweep grids (see :func:`spherical_sweep`), n = N/2^num_downsample,
                h x w = panorama size / 2^num_downsample.
            iters: recurrent iterations (default: ``self.iters``).
            test_mode: return only the final prediction, clamped to [0, N-1], and skip the upsampling
                masks of the earlier iterations.

        Returns:
            Training: list of ``iters`` predictions [B, 1, 2^k h, 2^k w] (k = num_downsample),
            inverse-depth index in full-sweep units (0..N-1, unclamped). Test mode: the last one, clamped.
        """
        iters = self.iters if iters is None else iters
        if iters < 1:
            raise ValueError(f"iters must be >= 1, got {iters}")
        if imgs.dim() != 5 or imgs.shape[1] != NUM_CAMERAS:
            raise ValueError(f"imgs must be [B, 4, Cin, H, W], got {tuple(imgs.shape)}")
        b = imgs.shape[0]
        device = imgs.device
        factor = 2**self.num_downsample
        amp = self._autocast_factory(device)

        # 'all' recomputes everything (checkpoint's own saved-tensor hooks); 'light' and 'cheap' parts of it.
        level = self.recompute if torch.is_grad_enabled() and self.training else "none"
        checkpointing = level == "all"
        if level != "none":
            # Every level but 'none' recomputes the extractor: its activations (16 maps of 4 cameras at half
            # resolution; paper size, C = 4: ~360 MB) for one more extractor forward pass in the backward pass.
            feats = torch.utils.checkpoint.checkpoint(self._encode_recomputable(amp), imgs.flatten(0, 1),
                                                      use_reentrant=False)
        else:
            with amp():
                feats = self.encoder(imgs.flatten(0, 1))
        feats = feats.float()
        fused = self.volume_gen.supports_fused and min(feats.shape[-2:]) >= 2
        if fused:
            fisheye = feats.view(b, NUM_CAMERAS, *feats.shape[1:])
            if checkpointing and self._volumes_need_grad(feats):
                reference, corr = torch.utils.checkpoint.checkpoint(self._volumes_fast, fisheye, grids, amp,
                                                                    use_reentrant=False)
            else:
                reference, corr = self._volumes_fast(fisheye, grids, amp)
            del fisheye  # a view of feats: it would keep the features alive through the iterations
            # [B, C, h, w, n] view of the channels-last reference volume; it is the context volume too.
            context_volume = reference.permute(0, 4, 1, 2, 3)
            corr_fn = CorrPyramid.from_correlation(corr, num_levels=self.corr_levels, radius=self.corr_radius)
            del corr
        else:
            volumes = spherical_sweep(feats.view(b, NUM_CAMERAS, *feats.shape[1:]), grids)
            with amp():
                reference, target = self.volume_gen(volumes, grids)
            del volumes
            reference, target = reference.float(), target.float()
            context_volume = reference
            corr_fn = CorrPyramid(reference, target, num_levels=self.corr_levels, radius=self.corr_radius)
            del target
        del feats

        # Training: the context reads' gradients (first plane, lookups) go into one buffer (romnistereo.accel.gradbank).
        bank = None
        if fused and isinstance(self.context, AdaptiveContext) and reference.requires_grad:
            bank = GradientBank(reference)
        with amp():
            net, inp = self.context.initial(context_volume, bank=bank) if bank is not None else \
                self.context.initial(context_volume)
        net = net.float()

        h, w = context_volume.shape[2:4]
        index = context_volume.new_zeros(b, 1, h, w, dtype=torch.float32)
        predictions: list[Tensor] = []
        for itr in range(iters):
            index = index.detach()
            corr = corr_fn(index)
            if itr > 0:
                if bank is not None:
                    inp = self.context.lookup(context_volume, index, bank=bank)
                else:
                    inp = self.context.lookup(context_volume, index)
            skip_mask = test_mode and itr < iters - 1
            if checkpointing:
                net, delta, up_mask = torch.utils.checkpoint.checkpoint(
                    self._update, amp, net, inp, corr, index, skip_mask, "none", use_reentrant=False)
            else:
                net, delta, up_mask = self._update(amp, net, inp, corr, index, skip_mask, level)
            net = net.float()
            index = index + delta.float()
            if up_mask is not None:
                predictions.append(
                    convex_upsample(index, up_mask.float(), factor, circular_seam=self.seam_padding == "circular")
                )

        if test_mode:
            return predictions[-1].clamp(0, self.num_invdepth - 1)
        return predictions

    def _update(self, amp: Callable[[], contextlib.AbstractContextManager], net: Tensor, inp: Tensor, corr: Tensor,
                index: Tensor, no_upsample: bool, recompute: str) -> tuple[Tensor, Tensor, Tensor | None]:
        with amp():
            return self.update_block(net, inp, corr, index, no_upsample=no_upsample, recompute=recompute)

    # -- precision -------------------------------------------------------------------------------------------

    def _autocast_factory(self, device: torch.device) -> Callable[[], contextlib.AbstractContextManager]:
        if self.precision == "bf16":
            if device.type == "cpu" and not self._warned_bf16 and not _native_bf16_cpu():
                warnings.warn(
                    "precision='bf16' on a CPU without native bf16 units (AVX512-BF16/AMX): oneDNN emulates it and "
                    "it is much slower than fp32 here", RuntimeWarning, stacklevel=3)
                self._warned_bf16 = True
            return lambda: torch.autocast(device_type=device.type, dtype=torch.bfloat16)
        return lambda: _autocast(self.mixed_precision, device)

    # -- the fused sweep -> volume generation -> correlation -------------------------------------------------

    def clear_sweep_cache(self) -> None:
        """Forget the precomputed sweep tables (they are rebuilt on the next forward)."""
        self._sweep_tables.clear()

    def sweep_table(self, grids: Tensor, feature_size: tuple[int, int]) -> SweepTable:
        """The :class:`SweepTable` of ``grids`` for feature maps of ``feature_size``, cached.

        The cache holds the grid tensor itself (so its memory cannot be reused by another tensor while cached)
        and its version counter: an in-place change of the grids, or another grid tensor, builds a new table.
        """
        key = (grids.data_ptr(), tuple(grids.shape), tuple(grids.stride()), grids.dtype, grids.device,
               tuple(int(s) for s in feature_size))
        entry = self._sweep_tables.get(key)
        if entry is not None and entry[1] == grids._version:
            self._sweep_tables.move_to_end(key)
            return entry[2]
        table = SweepTable(grids, feature_size)
        self._sweep_tables[key] = (grids, grids._version, table)
        while len(self._sweep_tables) > MAX_SWEEP_TABLES:
            self._sweep_tables.popitem(last=False)
        return table

    def _encode_recomputable(self, amp: Callable[[], contextlib.AbstractContextManager]) -> Callable[[Tensor], Tensor]:
        """The extractor as a function for ``checkpoint``: its recomputation in the backward pass restores the
        BatchNorm running statistics afterwards, so that a step updates them once, as without checkpointing."""
        calls = [0]

        def encode(images: Tensor) -> Tensor:
            calls[0] += 1
            # (statistic, its value before the recomputation) for every BatchNorm buffer; none on the first call.
            saved = [(t, t.clone()) for m in self.encoder.modules() if calls[0] > 1
                     and isinstance(m, torch.nn.modules.batchnorm._BatchNorm)
                     for t in (m.running_mean, m.running_var, m.num_batches_tracked) if t is not None]
            try:
                with amp():
                    return self.encoder(images)
            finally:
                for t, before in saved:
                    t.copy_(before)

        return encode

    def _volumes_need_grad(self, feats: Tensor) -> bool:
        """Whether the volume stage must be differentiable: grad mode and features or generator parameters that need
        a gradient (a frozen extractor still trains the generator)."""
        return torch.is_grad_enabled() and (
            feats.requires_grad or any(p.requires_grad for p in self.volume_gen.parameters()))

    def _volumes_fast(
        self, feats: Tensor, grids: Tensor, amp: Callable[[], contextlib.AbstractContextManager]
    ) -> tuple[Tensor, Tensor]:
        """Sweep + volume generation + correlation on channels-last volumes (see :mod:`romnistereo.model.sweep`).

        Returns (reference [B, h, w, n, C] float32, correlation [B, h, w, n] float32, already / sqrt(C)).
        """
        if grids.dim() != 5 or grids.shape[0] != NUM_CAMERAS or grids.shape[-1] != 2:
            raise ValueError(f"grids must be [4, h, w, n, 2], got {tuple(grids.shape)}")
        b, cams, c, hf, wf = feats.shape
        _, h, w, n, _ = grids.shape
        sweep = self.sweep_table(grids, (hf, wf))
        gen = self.volume_gen
        columns = torch.arange(h * w, device=feats.device) % w
        norm = math.sqrt(c)
        coords = [sweep.coords(cam) for cam in range(cams)]
        if self._volumes_need_grad(feats):
            # Training: whole volumes through autograd (the gather's backward is a sparse S^T product).
            sweep.build_transposed()
            refs, corrs = [], []
            for bi in range(b):
                with amp():
                    tables = [gen.fisheye_tables(cam, sweep.feature_table(feats[bi, cam], cam), coords[cam])
                              for cam in range(cams)]
                    fused_pass = gen.training_volumes(tables, sweep)
                if fused_pass is not None:
                    refs.append(fused_pass[0])
                    corrs.append(fused_pass[1])
                    continue
                gathered = [[sweep_gather(t, sweep, cam).view(h * w, n, -1) for t in ts]
                            for cam, ts in enumerate(tables)]
                with amp():
                    ref, tgt = gen.combine(gathered, columns, w)
                ref, tgt = ref.float(), tgt.float()
                refs.append(ref)
                corrs.append(torch.linalg.vecdot(ref, tgt) / norm)
            # One sample: views, not a stacked copy.
            stack = (lambda ts: ts[0][None]) if b == 1 else torch.stack
            return stack(refs).view(b, h, w, n, c), stack(corrs).view(b, h, w, n)

        # Inference: fused in chunks of whole rays; only the reference volume and the correlation are stored.
        reference = feats.new_empty(b, h * w, n, c)
        corr = feats.new_empty(b, h * w, n)
        ones = feats.new_ones(c)
        rays = max(VOLUME_CHUNK_MIN_RAYS, VOLUME_CHUNK_ELEMENTS // (n * c))
        bounds = sweep.chunk_bounds(rays * n)
        for bi in range(b):
            with amp():
                tables = [[_pad_width(t) for t in gen.fisheye_tables(cam, sweep.feature_table(feats[bi, cam], cam),
                                                                      coords[cam])]
                          for cam in range(cams)]
            for bound in bounds:
                s, e = bound[0], bound[1]
                q0, q1 = s // n, e // n
                gathered = [[g.view(q1 - q0, n, -1) for g in sweep.gather_many(ts, cam, s, e,
                                                                                sweep.chunk_entries(bound, cam))]
                            for cam, ts in enumerate(tables)]
                with amp():
                    ref, tgt = gen.combine(gathered, columns[q0:q1], w, reference_out=reference[bi, q0:q1])
                # <ref, tgt> over channels as a matrix-vector product (3x faster than a reduction for small C).
                prod = torch.mul(ref.float(), tgt.float()).view(-1, c)
                torch.mv(prod, ones, out=corr[bi, q0:q1].view(-1))
                # Free this chunk's temporaries before the next chunk's are made (else both are held at once).
                del gathered, ref, tgt, prod
        corr.div_(norm)
        return reference.view(b, h, w, n, c), corr.view(b, h, w, n)


def _pad_width(table: Tensor) -> Tensor:
    """Zero columns up to a width the gather kernel (fbgemm) runs fast: 8 or 16 for narrower tables (a 4- or
    12-wide table gathers ~2.5x slower than an 8- or 16-wide one on AVX2 Zen 1, see BENCHMARKS.md). An 8-wide table
    (C = 4 with the adaptive generators) stays 8 wide."""
    width = table.shape[-1]
    target = 8 if width <= 8 else 16 if width <= 16 else width
    if target == width or table.device.type != "cpu":
        return table
    return torch.nn.functional.pad(table, (0, target - width))


def _native_bf16_cpu() -> bool:
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except Exception:  # noqa: BLE001 - an old or unusual build
        return False
