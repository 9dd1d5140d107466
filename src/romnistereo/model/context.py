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
from romnistereo.accel.gradbank import GradientBank


def sample_depth_linear(
    volume: Tensor, index: Tensor, zero_beyond_last_plane: bool = True, bank: GradientBank | None = None
) -> Tensor:
    """Linearly interpolate a feature volume along its depth axis.

    Args:
        volume: [B, C, h, w, n] feature volume; plane k is at inverse-depth index k (half-sweep units).
        index: [B, 1, h, w] fractional inverse-depth index in the same units.
        zero_beyond_last_plane: reproduce the official ``volume_sample``: an index at or beyond the last
            plane (index >= n-1) gives ZEROS (its edge branch never triggers). The published weights were
            trained with this behaviour, so it is the default. If False: clamped linear interpolation
            (index clamped to [0, n-1], the last plane for index >= n-1).
            In both modes an index below 0 gives plane 0.
        bank: for a volume stored channels-last and read many times in training, a :class:`GradientBank`
            of its [B, h, w, n, C] storage: the reads' gradients then go into one shared buffer.

    Returns:
        [B, C, h, w] sampled features.
    """
    b, c, h, w, n = volume.shape
    idx = torch.nan_to_num(index, nan=0.0).clamp(0, n - 1)  # NaN would become an out-of-range gather index
    if n == 1:
        out = volume[..., 0]
        return out * (index < 0).to(out.dtype) if zero_beyond_last_plane else out
    # Floor clamped to n-2 so that floor+1 is a valid plane: index n-1 reads plane n-1 with weight 1.
    i0 = idx.floor().clamp(max=n - 2)
    w1 = idx - i0
    w0 = (i0 + 1) - idx
    i0 = i0.long()
    if volume.permute(0, 2, 3, 4, 1).is_contiguous():
        return _sample_channels_last(volume, index, i0, w0, w1, zero_beyond_last_plane, bank)
    gather_shape = (b, c, h, w, 1)
    f0 = torch.gather(volume, 4, i0.unsqueeze(-1).expand(gather_shape)).squeeze(-1)
    f1 = torch.gather(volume, 4, (i0 + 1).unsqueeze(-1).expand(gather_shape)).squeeze(-1)
    out = w0.to(volume.dtype) * f0 + w1.to(volume.dtype) * f1
    if zero_beyond_last_plane:
        out = out * (index < n - 1).to(out.dtype)
    return out


def _read_planes(storage: Tensor, first: Tensor, w0: Tensor, w1: Tensor) -> Tensor:
    rows = storage.reshape(-1, storage.shape[-1])
    planes = torch.index_select(rows, 0, torch.cat((first, first + 1)))
    return w0 * planes[: first.numel()] + w1 * planes[first.numel() :]


def _read_planes_backward(buffer: Tensor, grad: Tensor, first: Tensor, w0: Tensor, w1: Tensor) -> None:
    rows = buffer.view(-1, buffer.shape[-1])
    rows.index_add_(0, first, grad * w0)
    rows.index_add_(0, first + 1, grad * w1)


def _first_plane(storage: Tensor) -> Tensor:
    """Plane 0 of a channels-last volume's storage [B, h, w, n, C] -> [B, C, h, w] (contiguous)."""
    return storage[..., 0, :].permute(0, 3, 1, 2).contiguous()


def _first_plane_backward(buffer: Tensor, grad: Tensor) -> None:
    buffer[..., 0, :].add_(grad.permute(0, 2, 3, 1))


def _sample_channels_last(
    volume: Tensor, index: Tensor, i0: Tensor, w0: Tensor, w1: Tensor, zero_beyond_last_plane: bool,
    bank: GradientBank | None,
) -> Tensor:
    """:func:`sample_depth_linear` for a volume stored channels-last ([B, h, w, n, C] in memory): two row gathers
    of C contiguous values per pixel instead of 2C strided gathers. Same arithmetic, same result."""
    b, c, h, w, n = volume.shape
    first = ((torch.arange(b * h * w, device=volume.device) * n).view(b, 1, h, w) + i0).view(-1)
    w0 = w0.permute(0, 2, 3, 1).reshape(-1, 1).to(volume.dtype)  # [B*h*w, 1]
    w1 = w1.permute(0, 2, 3, 1).reshape(-1, 1).to(volume.dtype)
    if zero_beyond_last_plane:
        keep = (index.permute(0, 2, 3, 1) < n - 1).reshape(-1, 1).to(volume.dtype)
        w0, w1 = w0 * keep, w1 * keep
    storage = volume.permute(0, 2, 3, 4, 1)
    if bank is not None and bank.active:
        out = bank.read(_read_planes, _read_planes_backward, first, w0, w1)
    else:
        out = _read_planes(storage, first, w0, w1)
    return out.view(b, h, w, c).permute(0, 3, 1, 2).contiguous()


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

    def initial(self, context_volume: Tensor, bank: GradientBank | None = None) -> tuple[Tensor, Tensor]:
        """``bank``: optional :class:`GradientBank` of the volume's channels-last storage: the first plane's
        gradient then goes into the lookups' buffer (not into a zero volume of its own that autograd adds to it)."""
        # Contiguous (NCHW): a channels-last volume's plane would hand its layout to the hidden state, and from there
        # to every update-block conv, whose weight gradients are ~3x slower on channels-last inputs.
        if bank is not None and bank.active:
            context = bank.read(_first_plane, _first_plane_backward)
        else:
            context = context_volume[..., 0].contiguous()
        return torch.tanh(self.state_conv(context)), torch.relu(context)

    def lookup(self, context_volume: Tensor, index: Tensor, bank: GradientBank | None = None) -> Tensor:
        """``bank``: optional :class:`GradientBank` of the volume's channels-last storage (see
        :func:`sample_depth_linear`)."""
        return torch.relu(sample_depth_linear(context_volume, index, self.zero_beyond_last_plane, bank))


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
