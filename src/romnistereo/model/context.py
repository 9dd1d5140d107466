"""Context for the recurrent update (paper Sec. III-B, last paragraph, and Sec. III-C).

Two interchangeable strategies behind one interface (:class:`ContextModule`):

- :class:`AdaptiveContext` (the paper's, official): the context volume is the reference volume; the
  context map is sampled linearly along depth at the current estimate every iteration; the initial
  hidden state is tanh(state_conv(context map at inverse-depth index 0)).
- :class:`ZeroContext` (ablation "w/o adaptive context"): a fixed all-zero context map and an all-zero
  initial hidden state. The paper does not say how the hidden state was initialised in that ablation;
  we chose zeros because tanh(state_conv(0)) would be a constant that, in training mode, BatchNorm
  reduces to tanh(beta) and whose conv parameters could never learn. So ZeroContext has no parameters.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from romnistereo.model.extractor import ConvBNReLU


def sample_depth_linear(volume: Tensor, index: Tensor, zero_beyond_last_plane: bool = True) -> Tensor:
    """Linearly interpolate a feature volume along its depth axis.

    Args:
        volume: [B, C, h, w, n] feature volume; plane k is at inverse-depth index k (half-sweep units).
        index: [B, 1, h, w] fractional inverse-depth index in the same units.
        zero_beyond_last_plane: reproduce the official ``volume_sample``: an index at or beyond the last
            plane (index >= n-1) gives ZEROS (its edge branch never triggers). The published weights were
            trained with this behaviour, so it is the default. If False: clamped linear interpolation
            (index clamped to [0, n-1], the last plane for index >= n-1).
            In both modes an index below 0 gives plane 0.

    Returns:
        [B, C, h, w] sampled features.
    """
    b, c, h, w, n = volume.shape
    if n == 1:
        out = volume[..., 0]
        return out * (index < 0).to(out.dtype) if zero_beyond_last_plane else out
    i0, w0, w1 = depth_taps(index, n)
    gather_shape = (b, c, h, w, 1)
    f0 = torch.gather(volume, 4, i0.unsqueeze(-1).expand(gather_shape)).squeeze(-1)
    f1 = torch.gather(volume, 4, (i0 + 1).unsqueeze(-1).expand(gather_shape)).squeeze(-1)
    out = w0.to(volume.dtype) * f0 + w1.to(volume.dtype) * f1
    if zero_beyond_last_plane:
        out = out * (index < n - 1).to(out.dtype)
    return out


def depth_taps(index: Tensor, n: int) -> tuple[Tensor, Tensor, Tensor]:
    """The two planes and weights of a linear read along n >= 2 planes: index [B, 1, h, w] -> (first plane
    [B, 1, h, w] long, its weight, the next plane's weight); the index is clamped to [0, n-1] (NaN reads plane 0)."""
    idx = torch.nan_to_num(index, nan=0.0).clamp(0, n - 1)  # NaN would become an out-of-range gather index
    # Floor clamped to n-2 so that floor+1 is a valid plane: index n-1 reads plane n-1 with weight 1.
    i0 = idx.floor().clamp(max=n - 2)
    return i0.long(), (i0 + 1) - idx, idx - i0


class ContextModule(nn.Module):
    """Interface of a context strategy.

    ``initial(context_volume) -> (hidden, context)``: the GRU's initial hidden state [B, hidden, h, w]
    and the first context input [B, C, h, w].
    ``lookup(context_volume, index) -> context``: the context input [B, C, h, w] at the current
    inverse-depth index [B, 1, h, w] (half-sweep units), for iterations after the first.
    ``context_volume`` is the reference volume [B, C, h, w, n].
    """

    def initial(self, context_volume: Tensor) -> tuple[Tensor, Tensor]:
        raise NotImplementedError

    def lookup(self, context_volume: Tensor, index: Tensor) -> Tensor:
        raise NotImplementedError


class AdaptiveContext(ContextModule):
    """Adaptive context (official).

    Args:
        channels: C, context channels (= channels of the reference volume).
        hidden_channels: GRU hidden channels (2C).
        zero_beyond_last_plane: see :func:`sample_depth_linear` (True reproduces the official model).

    ``state_conv`` (1x1 conv + BN, no ReLU) has the official ``state_conv`` layout (``.conv``, ``.bn``).
    The context input is relu(context map); the hidden state is tanh(state_conv(context map at index 0)).
    """

    def __init__(self, channels: int, hidden_channels: int, zero_beyond_last_plane: bool = True) -> None:
        super().__init__()
        self.zero_beyond_last_plane = zero_beyond_last_plane
        self.state_conv = ConvBNReLU(channels, hidden_channels, 1, padding=0, relu=False)

    def initial(self, context_volume: Tensor) -> tuple[Tensor, Tensor]:
        context = context_volume[..., 0].contiguous()
        return torch.tanh(self.state_conv(context)), torch.relu(context)

    def lookup(self, context_volume: Tensor, index: Tensor) -> Tensor:
        return torch.relu(sample_depth_linear(context_volume, index, self.zero_beyond_last_plane))


class ZeroContext(ContextModule):
    """Fixed zero context map and zero initial hidden state (ablation); no parameters.

    Args:
        channels: C, context channels (the GRU still takes C context channels, all zero).
        hidden_channels: GRU hidden channels (2C).
        zero_beyond_last_plane: accepted for a uniform factory signature; unused (nothing is sampled).
    """

    def __init__(self, channels: int, hidden_channels: int, zero_beyond_last_plane: bool = True) -> None:
        super().__init__()
        self.channels = channels
        self.hidden_channels = hidden_channels

    def initial(self, context_volume: Tensor) -> tuple[Tensor, Tensor]:
        b, _, h, w, _ = context_volume.shape
        hidden = context_volume.new_zeros(b, self.hidden_channels, h, w)
        return hidden, context_volume.new_zeros(b, self.channels, h, w)

    def lookup(self, context_volume: Tensor, index: Tensor) -> Tensor:
        b, _, h, w, _ = context_volume.shape
        return context_volume.new_zeros(b, self.channels, h, w)
