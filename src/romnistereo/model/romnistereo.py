"""The RomniStereo network: extractor -> cost volume (spherical sweep, volume generator, correlation) -> context
-> M x (correlation lookup -> ConvGRU update -> residual) -> convex upsampling (paper Sec. III).

Units. The sweep grids sample n = N / 2^num_downsample spheres (every 2^num_downsample-th of the N
inverse depths) at 1/2^num_downsample of the panorama resolution. The recurrent estimate lives on that
grid in *half-sweep* units (plane k of the n planes); convex upsampling multiplies it by
factor = 2^num_downsample, so every returned prediction is an inverse-depth index in units of the full
N-sample sweep (0..N-1), at full resolution, exactly as the official code.

This is the reference implementation, plain PyTorch on any device; :mod:`romnistereo.accel` swaps some of its
components for faster drop-ins from outside (``romnistereo.accel.accelerate``).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Literal

import torch
from torch import Tensor, nn
from torch.profiler import record_function

from romnistereo.model.context import AdaptiveContext, ContextModule, ZeroContext
from romnistereo.model.cost_volume import CostVolume
from romnistereo.model.extractor import UnaryExtractor
from romnistereo.model.generators import OppositeAdaptive, VolumeGenerator
from romnistereo.model.sweep import NUM_CAMERAS
from romnistereo.model.update import SeamPadding, UpdateBlock
from romnistereo.model.upsample import convex_upsample

VolumeGeneratorSpec = VolumeGenerator | Callable[..., VolumeGenerator] | None
ContextSpec = Literal["adaptive", "zero"] | ContextModule | Callable[..., ContextModule]
Precision = Literal["fp32", "bf16"]
PRECISIONS = ("fp32", "bf16")

#: Every BatchNorm kind (the lazy ones subclass these).
BATCH_NORMS = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d, nn.SyncBatchNorm)


def _autocast(enabled: bool, device: torch.device) -> contextlib.AbstractContextManager:
    """CUDA fp16 autocast where the official code uses it; a no-op elsewhere.

    The official code uses ``torch.cuda.amp.autocast``, which does nothing on CPU; keeping that makes a
    checkpoint trained with mixed precision give the same (fp32) results on CPU.
    """
    if enabled and device.type == "cuda":
        return torch.autocast(device_type="cuda", dtype=torch.float16)
    return contextlib.nullcontext()


class RomniStereo(nn.Module):
    """Recurrent omnidirectional stereo network.

    Args:
        base_channel: C, channels of the extractor, volumes and context (4, 8, 32, 64 in the paper);
            the GRU hidden state has 2C channels.
        use_rgb: the images have 3 channels (else grey: input channels are summed to one).
        encoder_downsample_twice: the extractor outputs 1/4 instead of 1/2 resolution features.
        encoder_centred_init: initialise the extractor's final conv kernel to zero mean per output channel
            (:class:`UnaryExtractor`'s ``centred_init``); weights loaded afterwards replace it.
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
            (CUDA, or a CPU with AVX512-BF16/AMX); elsewhere oneDNN emulates it slowly.
            Takes precedence over ``mixed_precision``.
    """

    def __init__(
        self,
        base_channel: int = 4,
        use_rgb: bool = False,
        encoder_downsample_twice: bool = False,
        encoder_centred_init: bool = False,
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
    ) -> None:
        super().__init__()
        if seam_padding not in ("zeros", "circular"):
            raise ValueError(f"seam_padding must be 'zeros' or 'circular', got {seam_padding!r}")
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        self.precision = precision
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

        self.encoder = UnaryExtractor(base_channel, use_rgb, encoder_downsample_twice, encoder_centred_init)
        if volume_generator is None:
            volume_generator = OppositeAdaptive(base_channel, grid_embedding=True)
        elif not isinstance(volume_generator, nn.Module):
            volume_generator = volume_generator(channels=base_channel)
        if not isinstance(volume_generator, VolumeGenerator):
            raise TypeError(f"volume_generator must build a VolumeGenerator, got {type(volume_generator)}")
        self.volume_gen = volume_generator
        self.cost_volume = CostVolume(corr_levels, corr_radius)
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
        """Put every BatchNorm (any kind, SyncBatchNorm included) in eval mode: running statistics frozen. A later
        ``train()`` undoes it."""
        for m in self.modules():
            if isinstance(m, BATCH_NORMS):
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
        factor = 2**self.num_downsample
        amp = self._autocast_factory(imgs.device)

        with record_function("romni.encoder"):
            with amp():
                feats = self.encoder(imgs.flatten(0, 1))
            feats = feats.float()
            feats = feats.view(b, NUM_CAMERAS, *feats.shape[1:])

        with record_function("romni.cost_volume"):
            with amp():
                reference, corr = self.cost_volume(feats, grids, self.volume_gen)
            del feats
            corr_fn = self.cost_volume.pyramid(corr)
            del corr

        with record_function("romni.context"), amp():
            net, inp = self.context.initial(reference)
        net = net.float()

        h, w = reference.shape[2:4]
        index = reference.new_zeros(b, 1, h, w, dtype=torch.float32)
        predictions: list[Tensor] = []
        for itr in range(iters):
            index = index.detach()
            with record_function("romni.corr_lookup"):
                corr = corr_fn(index)
            if itr > 0:
                with record_function("romni.context"):
                    inp = self.context.lookup(reference, index)
            skip_mask = test_mode and itr < iters - 1
            with record_function("romni.update"), amp():
                net, delta, up_mask = self.update_block(net, inp, corr, index, no_upsample=skip_mask)
            net = net.float()
            index = index + delta.float()
            if up_mask is not None:
                with record_function("romni.upsample"):
                    predictions.append(convex_upsample(index, up_mask.float(), factor,
                                                       circular_seam=self.seam_padding == "circular"))

        if test_mode:
            return predictions[-1].clamp(0, self.num_invdepth - 1)
        return predictions

    # -- precision -------------------------------------------------------------------------------------------

    def _autocast_factory(self, device: torch.device) -> Callable[[], contextlib.AbstractContextManager]:
        if self.precision == "bf16":
            return lambda: torch.autocast(device_type=device.type, dtype=torch.bfloat16)
        return lambda: _autocast(self.mixed_precision, device)
