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

from romnistereo.model.recompute import CheapRecompute, cheap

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

    def forward(self, x: Tensor) -> Tensor:
        """x: [B, Cin, h, w] -> [B, Cout, h, w]."""
        ph, pw = self.padding
        if self.seam_padding == "circular" and pw > 0:
            x = F.pad(x, (pw, pw, 0, 0), mode="circular")
            pw = 0
        return F.conv2d(x, self.weight, self.bias, padding=(ph, pw))


class DepthHead(nn.Module):
    """Residual inverse-depth head: hidden [B, 2C, h, w] -> delta index [B, 1, h, w] (half-sweep units)."""

    def __init__(self, input_dim: int, hidden_dim: int = 128, output_dim: int = 1, seam_padding: SeamPadding = "zeros"):
        super().__init__()
        self.conv1 = PanoConv2d(input_dim, hidden_dim, 3, 1, seam_padding)
        self.conv2 = PanoConv2d(hidden_dim, output_dim, 3, 1, seam_padding)

    def forward(self, x: Tensor, rc: CheapRecompute | None = None) -> Tensor:
        # The 128-channel hidden layer is recomputed from the 2C-channel input in training (see ``rc``).
        return self.conv2(cheap(rc, self._hidden, x))

    def _hidden(self, x: Tensor) -> Tensor:
        return torch.relu_(self.conv1(x))


class ConvGRU(nn.Module):
    """Convolutional GRU: h [B, hidden, h, w], x [B, input, h, w] -> new h [B, hidden, h, w].

    z = sigmoid(convz([h, x])), r = sigmoid(convr([h, x])), q = tanh(convq([r h, x])), h' = (1 - z) h + z q.
    """

    def __init__(self, hidden_dim: int, input_dim: int, kernel_size: int = 3, seam_padding: SeamPadding = "zeros"):
        super().__init__()
        pad = kernel_size // 2
        self.convz = PanoConv2d(hidden_dim + input_dim, hidden_dim, kernel_size, pad, seam_padding)
        self.convr = PanoConv2d(hidden_dim + input_dim, hidden_dim, kernel_size, pad, seam_padding)
        self.convq = PanoConv2d(hidden_dim + input_dim, hidden_dim, kernel_size, pad, seam_padding)

    def forward(self, h: Tensor, x: Tensor | list[Tensor], rc: CheapRecompute | None = None) -> Tensor:
        """``x`` may be given as a list of parts whose channel concatenation is the input. With ``rc``, training
        keeps the parts instead of their concatenation [h, x] (re-concatenated for the backward pass)."""
        parts = list(x) if isinstance(x, (list, tuple)) else [x]
        hx = cheap(rc, _cat_channels, h, *parts)
        z = torch.sigmoid(self.convz(hx))
        r = torch.sigmoid(self.convr(hx))
        q = torch.tanh(self.convq(torch.cat([r * h, *parts], dim=1)))
        return (1 - z) * h + z * q


def _cat_channels(*parts: Tensor) -> Tensor:
    return torch.cat(parts, dim=1)


class MotionEncoder(nn.Module):
    """Encodes the sampled correlation and the current estimate into 128 motion channels.

    corr [B, levels*(2r+1), h, w], index [B, 1, h, w] -> [B, 128, h, w] (127 features + the index).
    """

    def __init__(self, corr_planes: int, seam_padding: SeamPadding = "zeros") -> None:
        super().__init__()
        self.convc1 = PanoConv2d(corr_planes, 64, 1, 0, seam_padding)
        self.convc2 = PanoConv2d(64, 64, 3, 1, seam_padding)
        self.convd1 = PanoConv2d(1, 64, 7, 3, seam_padding)
        self.convd2 = PanoConv2d(64, 64, 3, 1, seam_padding)
        self.conv = PanoConv2d(128, 127, 3, 1, seam_padding)

    def forward(self, corr: Tensor, index: Tensor) -> Tensor:
        return torch.cat(self.features(corr, index), dim=1)

    def features(self, corr: Tensor, index: Tensor, rc: CheapRecompute | None = None) -> list[Tensor]:
        """The output as its two parts [127 features, index] (concatenated by :meth:`forward`). With ``rc``, the
        first layers' outputs (a 1x1 conv of the lookups, a 7x7 conv of the index) are recomputed in training."""
        # In-place ReLUs on fresh conv outputs: conv backward does not need its output, ReLU's uses its own. The
        # two branches' last ReLU runs on their concatenation, so that training keeps one copy of it, not two.
        cor = self.convc2(cheap(rc, self._corr_layer, corr))
        dep = self.convd2(cheap(rc, self._index_layer, index))
        both = F.relu(torch.cat([cor, dep], dim=1), inplace=True)
        del cor, dep  # not held through the 128 -> 127 conv (inference peak memory)
        return [F.relu(self.conv(both), inplace=True), index]

    def _corr_layer(self, corr: Tensor) -> Tensor:
        return F.relu(self.convc1(corr), inplace=True)

    def _index_layer(self, index: Tensor) -> Tensor:
        return F.relu(self.convd1(index), inplace=True)


MOTION_CHANNELS = 128


class MaskHead(nn.Sequential):
    """The convex-upsampling mask head: hidden [B, 2C, h, w] -> 3x3 conv -> ReLU -> 1x1 conv -> [B, 9 f^2, h, w].

    A ``Sequential`` (state_dict keys ``mask.0`` / ``mask.2`` as the official head) whose hidden layer is
    recomputed in training with ``rc`` (:mod:`romnistereo.model.recompute`)."""

    def forward(self, x: Tensor, rc: CheapRecompute | None = None) -> Tensor:
        return self[2](cheap(rc, self._hidden, x))

    def _hidden(self, x: Tensor) -> Tensor:
        return self[1](self[0](x))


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
        self.mask = MaskHead(
            PanoConv2d(hidden_dim, 128, 3, 1, seam_padding),
            nn.ReLU(inplace=True),
            PanoConv2d(128, factor**2 * 9, 1, 0, seam_padding),
        )

    def forward(
        self, net: Tensor, inp: Tensor, corr: Tensor, index: Tensor, no_upsample: bool = False,
        recompute: str = "none",
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        """Args: net [B, 2C, h, w] hidden; inp [B, C, h, w] context; corr [B, levels*(2r+1), h, w];
        index [B, 1, h, w] current estimate (half-sweep units); recompute: in grad mode, what to recompute in the
        backward pass instead of keeping (:mod:`romnistereo.model.recompute`; same gradients): 'light' the GRU's
        input concatenation and the motion encoder's first layers, 'cheap' also the heads' hidden layers; any
        other value ('none', or 'all', where the caller checkpoints the whole block) nothing.

        Returns (new hidden [B, 2C, h, w], delta index [B, 1, h, w], upsampling mask
        [B, 9*factor^2, h, w] scaled by 0.25, or None with ``no_upsample``).
        """
        with CheapRecompute(recompute in ("light", "cheap")) as rc:
            heads = rc if recompute == "cheap" else None
            with record_function("romni.update.motion_encoder"):
                motion = self.encoder.features(corr, index, rc)
            with record_function("romni.update.gru"):
                net = self.gru(net, [inp, *motion], rc)
            del motion  # 128 channels: not held through the heads (inference peak memory)
            with record_function("romni.update.heads"):
                delta = self.depth_head(net, heads)
                # Scale the mask to balance gradients (RAFT).
                mask = None if no_upsample else 0.25 * self.mask(net, heads)
            return net, delta, mask
