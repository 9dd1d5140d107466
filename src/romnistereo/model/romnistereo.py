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
from collections.abc import Callable
from typing import Literal

import torch
from torch import Tensor, nn

from romnistereo.model.context import AdaptiveContext, ContextModule, ZeroContext
from romnistereo.model.corr import CorrPyramid
from romnistereo.model.extractor import UnaryExtractor
from romnistereo.model.generators import OppositeAdaptive, VolumeGenerator
from romnistereo.model.sweep import NUM_CAMERAS, spherical_sweep
from romnistereo.model.update import SeamPadding, UpdateBlock
from romnistereo.model.upsample import convex_upsample

VolumeGeneratorSpec = VolumeGenerator | Callable[..., VolumeGenerator] | None
ContextSpec = Literal["adaptive", "zero"] | ContextModule | Callable[..., ContextModule]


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
    ) -> None:
        super().__init__()
        if seam_padding not in ("zeros", "circular"):
            raise ValueError(f"seam_padding must be 'zeros' or 'circular', got {seam_padding!r}")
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

        with _autocast(self.mixed_precision, device):
            feats = self.encoder(imgs.flatten(0, 1))
        feats = feats.float().view(b, NUM_CAMERAS, *feats.shape[1:])
        volumes = spherical_sweep(feats, grids)

        with _autocast(self.mixed_precision, device):
            reference, target = self.volume_gen(volumes, grids)
        del volumes
        reference, target = reference.float(), target.float()
        # The context volume is the reference volume itself (no copy).
        context_volume = reference

        with _autocast(self.mixed_precision, device):
            net, inp = self.context.initial(context_volume)
        corr_fn = CorrPyramid(reference, target, num_levels=self.corr_levels, radius=self.corr_radius)
        del target

        index = reference.new_zeros(b, 1, *reference.shape[2:4])
        predictions: list[Tensor] = []
        for itr in range(iters):
            index = index.detach()
            corr = corr_fn(index)
            if itr > 0:
                inp = self.context.lookup(context_volume, index)
            skip_mask = test_mode and itr < iters - 1
            with _autocast(self.mixed_precision, device):
                net, delta, up_mask = self.update_block(net, inp, corr, index, no_upsample=skip_mask)
            index = index + delta.float()
            if up_mask is not None:
                predictions.append(
                    convex_upsample(index, up_mask.float(), factor, circular_seam=self.seam_padding == "circular")
                )

        if test_mode:
            return predictions[-1].clamp(0, self.num_invdepth - 1)
        return predictions
