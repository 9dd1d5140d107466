"""Recurrent update block (adapted from RAFT-Stereo; paper Sec. III-C).

Layer names and shapes are the official ones (``update_block.encoder.convc1``, ``.gru.convz``,
``.depth_head.conv1``, ``.mask.0`` ...), so the published weights load. Every conv here works on the
half-resolution panorama; :class:`PanoConv2d` optionally pads its left/right seam circularly.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.profiler import record_function

SeamPadding = Literal["zeros", "circular"]


class PanoConv2d(nn.Conv2d):
    """``nn.Conv2d`` (stride 1, 'same' padding) on an equirectangular panorama.

    With ``seam_padding='zeros'`` it is a plain zero-padded conv (the official behaviour). With
    ``'circular'`` the width (longitude) is padded circularly, since column 0 and column w-1 are
    neighbours on the sphere; the height (latitude) stays zero-padded. Same parameters either way.
    """

    def __init__(
        self, in_channels: int, out_channels: int, kernel_size: int, padding: int, seam_padding: SeamPadding = "zeros"
    ) -> None:
        if seam_padding not in ("zeros", "circular"):
            raise ValueError(f"seam_padding must be 'zeros' or 'circular', got {seam_padding!r}")
        super().__init__(in_channels, out_channels, kernel_size, padding=padding)
        self.seam_padding = seam_padding

    def pad_seam(self, x: Tensor) -> tuple[Tensor, tuple[int, int]]:
        """x [B, Cin, h, w] with its seam padded circularly where chosen, and the (height, width) zero padding the
        conv still applies."""
        ph, pw = self.padding
        if self.seam_padding == "circular" and pw > 0:
            return F.pad(x, (pw, pw, 0, 0), mode="circular"), (ph, 0)
        return x, (ph, pw)

    def forward(self, x: Tensor) -> Tensor:
        """x: [B, Cin, h, w] -> [B, Cout, h, w]."""
        x, padding = self.pad_seam(x)
        return F.conv2d(x, self.weight, self.bias, padding=padding)


class DepthHead(nn.Module):
    """Residual inverse-depth head: hidden [B, 2C, h, w] -> delta index [B, 1, h, w] (half-sweep units)."""

    def __init__(self, input_dim: int, hidden_dim: int = 128, output_dim: int = 1, seam_padding: SeamPadding = "zeros"):
        super().__init__()
        self.conv1 = PanoConv2d(input_dim, hidden_dim, 3, 1, seam_padding)
        self.conv2 = PanoConv2d(hidden_dim, output_dim, 3, 1, seam_padding)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv2(self.relu(self.conv1(x)))


class ConvGRU(nn.Module):
    """Convolutional GRU: h [B, hidden, h, w] and inputs x_list (their channel concatenation x [B, input, h, w]) ->
    new h [B, hidden, h, w].

    z = sigmoid(convz([h, x])), r = sigmoid(convr([h, x])), q = tanh(convq([r h, x])), h' = (1 - z) h + z q.
    """

    def __init__(self, hidden_dim: int, input_dim: int, kernel_size: int = 3, seam_padding: SeamPadding = "zeros"):
        super().__init__()
        pad = kernel_size // 2
        self.convz = PanoConv2d(hidden_dim + input_dim, hidden_dim, kernel_size, pad, seam_padding)
        self.convr = PanoConv2d(hidden_dim + input_dim, hidden_dim, kernel_size, pad, seam_padding)
        self.convq = PanoConv2d(hidden_dim + input_dim, hidden_dim, kernel_size, pad, seam_padding)

    def forward(self, h: Tensor, *x_list: Tensor) -> Tensor:
        hx = torch.cat([h, *x_list], dim=1)
        z = torch.sigmoid(self.convz(hx))
        r = torch.sigmoid(self.convr(hx))
        q = torch.tanh(self.convq(torch.cat([r * h, *x_list], dim=1)))
        return (1 - z) * h + z * q


class MotionEncoder(nn.Module):
    """Encodes the sampled correlation and the current estimate into 128 motion channels.

    corr [B, levels*(2r+1), h, w], index [B, 1, h, w] -> (features [B, 127, h, w], index): the motion channels as
    their two parts, which the GRU concatenates with its other inputs (no separate 128-channel copy).
    """

    def __init__(self, corr_planes: int, seam_padding: SeamPadding = "zeros") -> None:
        super().__init__()
        self.convc1 = PanoConv2d(corr_planes, 64, 1, 0, seam_padding)
        self.convc2 = PanoConv2d(64, 64, 3, 1, seam_padding)
        self.convd1 = PanoConv2d(1, 64, 7, 3, seam_padding)
        self.convd2 = PanoConv2d(64, 64, 3, 1, seam_padding)
        self.conv = PanoConv2d(128, 127, 3, 1, seam_padding)

    def forward(self, corr: Tensor, index: Tensor) -> tuple[Tensor, Tensor]:
        # In-place ReLUs on fresh conv outputs (conv backward does not need its output). The two branches' last ReLU
        # runs on their concatenation, so that training keeps one copy of it, not two.
        cor = self.convc2(F.relu(self.convc1(corr), inplace=True))
        dep = self.convd2(F.relu(self.convd1(index), inplace=True))
        both = F.relu(torch.cat([cor, dep], dim=1), inplace=True)
        del cor, dep  # not held through the 128 -> 127 conv (inference peak memory)
        return F.relu(self.conv(both), inplace=True), index


MOTION_CHANNELS = 128


class UpdateBlock(nn.Module):
    """One recurrent step: motion encoding, GRU, residual head, convex-upsampling mask head.

    Args:
        hidden_dim: GRU hidden channels (2C).
        context_dim: context channels (C); the GRU input is context + 128 motion channels.
        corr_planes: channels of a correlation lookup, levels*(2r+1).
        num_downsample: the estimate is at 1/2^num_downsample of the output resolution.
        seam_padding: see :class:`PanoConv2d`.
    """

    def __init__(
        self,
        hidden_dim: int,
        context_dim: int,
        corr_planes: int,
        num_downsample: int = 1,
        seam_padding: SeamPadding = "zeros",
    ) -> None:
        super().__init__()
        factor = 2**num_downsample
        self.encoder = MotionEncoder(corr_planes, seam_padding)
        self.gru = ConvGRU(hidden_dim, MOTION_CHANNELS + context_dim, seam_padding=seam_padding)
        self.depth_head = DepthHead(hidden_dim, hidden_dim=128, output_dim=1, seam_padding=seam_padding)
        # state_dict keys mask.0 / mask.2, as the official head.
        self.mask = nn.Sequential(
            PanoConv2d(hidden_dim, 128, 3, 1, seam_padding),
            nn.ReLU(inplace=True),
            PanoConv2d(128, factor**2 * 9, 1, 0, seam_padding),
        )

    def forward(
        self, net: Tensor, inp: Tensor, corr: Tensor, index: Tensor, no_upsample: bool = False
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        """Args: net [B, 2C, h, w] hidden; inp [B, C, h, w] context; corr [B, levels*(2r+1), h, w];
        index [B, 1, h, w] current estimate (half-sweep units).

        Returns (new hidden [B, 2C, h, w], delta index [B, 1, h, w], upsampling mask
        [B, 9*factor^2, h, w] scaled by 0.25, or None with ``no_upsample``).
        """
        with record_function("romni.update.motion_encoder"):
            motion = self.encoder(corr, index)
        with record_function("romni.update.gru"):
            net = self.gru(net, inp, *motion)
        del motion  # 128 channels: not held through the heads (inference peak memory)
        with record_function("romni.update.heads"):
            delta = self.depth_head(net)
            # Scale the mask to balance gradients (RAFT).
            mask = None if no_upsample else 0.25 * self.mask(net)
        return net, delta, mask
