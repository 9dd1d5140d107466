"""Volume generators: four spherical feature volumes -> FoV-complete reference and target volumes.

Paper Sec. III-B. One interface (:class:`VolumeGenerator`), three interchangeable classes:

- :class:`Interleaving` (opposite interleaving of OmniMVS, no parameters),
- :class:`OppositeAdaptive` (the paper's opposite adaptive weighting, optionally with grid embedding;
  the official full model),
- :class:`AllWeighting` (softmax weighting of all four volumes).

Camera order everywhere is front, right, back, left (cam1..cam4).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from romnistereo.model.sweep import NUM_CAMERAS

FRONT, RIGHT, BACK, LEFT = 0, 1, 2, 3


def grid_embedding_channels(grids: Tensor, camera: int, dtype: torch.dtype) -> Tensor:
    """The sweep grid of one camera as 2 channels: [4, h, w, n, 2] -> [1, 2, h*w*n] (x then y)."""
    grid = grids[camera]
    return grid.reshape(1, -1, 2).transpose(1, 2).to(dtype)


class PointwiseMLP(nn.Module):
    """Per-voxel two-layer MLP over channels: in -> hidden (ReLU) -> out (no output activation).

    The parameters are held in 1x1x1 ``nn.Conv3d`` modules named ``linear1``/``linear2`` (weights
    [out, in, 1, 1, 1]) so that the official state_dict loads; the forward pass is a matmul over channels,
    which is the same computation without Conv3d's cost. The input is given as a list of parts whose
    channel concatenation is the MLP input, so the big volumes are never concatenated (copied); parts
    with batch size 1 (the grid embedding) broadcast over the batch.
    """

    def __init__(self, in_channels: int, hidden_channels: int, out_channels: int) -> None:
        super().__init__()
        self.linear1 = nn.Conv3d(in_channels, hidden_channels, (1, 1, 1))
        self.linear2 = nn.Conv3d(hidden_channels, out_channels, (1, 1, 1))

    def forward(self, parts: list[Tensor]) -> Tensor:
        """parts: tensors [B or 1, c_i, L] with sum(c_i) = in_channels -> [B, out_channels, L]."""
        w1 = self.linear1.weight.flatten(1)
        hidden: Tensor | None = None
        start = 0
        for part in parts:
            stop = start + part.shape[1]
            term = torch.matmul(w1[:, start:stop], part)
            hidden = term if hidden is None else hidden + term
            start = stop
        if hidden is None or start != w1.shape[1]:
            raise ValueError(f"MLP expects {w1.shape[1]} input channels, got {start}")
        hidden = torch.relu(hidden + self.linear1.bias[:, None])
        return torch.matmul(self.linear2.weight.flatten(1), hidden) + self.linear2.bias[:, None]


class VolumeGenerator(nn.Module):
    """Interface: ``forward(volumes, grids) -> (reference, target)``.

    Args of ``forward``:
        volumes: the four spherical feature volumes [S_f, S_r, S_b, S_l], each [B, C, h, w, n].
        grids: the sweep grids [4, h, w, n, 2] (normalised fisheye coordinates, -2 outside the FoV).

    Returns:
        (reference [B, C, h, w, n], target [B, C, h, w, n]). The reference volume also serves as the
        context volume of the adaptive context.
    """

    def forward(self, volumes: list[Tensor], grids: Tensor) -> tuple[Tensor, Tensor]:
        raise NotImplementedError


def check_volumes(volumes: Sequence[object], what: str = "spherical volumes") -> None:
    """A ValueError unless ``volumes`` has one entry per camera (``what`` names them in the message)."""
    if len(volumes) != NUM_CAMERAS:
        raise ValueError(f"expected {NUM_CAMERAS} {what}, got {len(volumes)}")


class Interleaving(VolumeGenerator):
    """Opposite interleaving (OmniMVS): binary, depth-independent column masks; no parameters.

    reference = front volume on the middle half of the panorama's columns (w/4 <= col < 3w/4), back
    volume on the two outer quarters; target = left volume (cam4) on the left half (col < w/2), right
    volume (cam2) on the right half.

    Args:
        channels: accepted (and ignored) so that every generator is built by the same factory call.
    """

    def __init__(self, channels: int | None = None) -> None:
        super().__init__()
        self.channels = channels

    @staticmethod
    def masks(width: int, device: torch.device | None = None) -> tuple[Tensor, Tensor]:
        """Column masks for a panorama of ``width`` columns: (front_columns [w], right_columns [w]) bool.

        ``front_columns`` is True where the reference takes the front volume (else back);
        ``right_columns`` is True where the target takes the right volume (else left).
        """
        col = torch.arange(width, device=device)
        # Integer comparisons so that the halves/quarters are exact for any width.
        front = (4 * col >= width) & (4 * col < 3 * width)
        right = 2 * col >= width
        return front, right

    def forward(self, volumes: list[Tensor], grids: Tensor) -> tuple[Tensor, Tensor]:
        check_volumes(volumes)
        s_f, s_r, s_b, s_l = volumes
        front, right = self.masks(s_f.shape[3], s_f.device)
        reference = torch.where(front[:, None], s_f, s_b)
        target = torch.where(right[:, None], s_r, s_l)
        return reference, target


class OppositeAdaptive(VolumeGenerator):
    """Opposite adaptive weighting (paper Eq. 3), the official RomniStereo volume generator.

    W_f = sigmoid(MLP_ref([S_f, S_b (, G_f, G_b)])), S_ref = W_f * S_f + (1 - W_f) * S_b,
    W_r = sigmoid(MLP_tgt([S_r, S_l (, G_r, G_l)])), S_tgt = W_r * S_r + (1 - W_r) * S_l.
    MLPs: 2C (+4 with grid embedding) -> C -> 1. The input channel order is that of the official
    concatenation ``cat([S_f, S_b, G_f, G_b])`` (each grid as channels x, y).

    Args:
        channels: C, channels of the spherical volumes.
        grid_embedding: feed the sweep grids of the two cameras to the MLPs (paper's grid embedding).
    """

    def __init__(self, channels: int, grid_embedding: bool = True) -> None:
        super().__init__()
        self.channels = channels
        self.grid_embedding = grid_embedding
        in_channels = 2 * channels + (4 if grid_embedding else 0)
        self.reference_mapping = PointwiseMLP(in_channels, channels, 1)
        self.target_mapping = PointwiseMLP(in_channels, channels, 1)

    def _weight(self, mlp: PointwiseMLP, first: Tensor, second: Tensor, cams: tuple[int, int], grids: Tensor) -> Tensor:
        b, _, h, w, n = first.shape
        parts = [first.flatten(2), second.flatten(2)]
        if self.grid_embedding:
            parts += [grid_embedding_channels(grids, cam, first.dtype) for cam in cams]
        return torch.sigmoid(mlp(parts)).view(b, 1, h, w, n)

    def weights(self, volumes: list[Tensor], grids: Tensor) -> tuple[Tensor, Tensor]:
        """(W_f, W_r), each [B, 1, h, w, n] in (0, 1): the weights of the front and of the right volume."""
        check_volumes(volumes)
        s_f, s_r, s_b, s_l = volumes
        w_f = self._weight(self.reference_mapping, s_f, s_b, (FRONT, BACK), grids)
        w_r = self._weight(self.target_mapping, s_r, s_l, (RIGHT, LEFT), grids)
        return w_f, w_r

    def forward(self, volumes: list[Tensor], grids: Tensor) -> tuple[Tensor, Tensor]:
        s_f, s_r, s_b, s_l = volumes
        w_f, w_r = self.weights(volumes, grids)
        # lerp(b, a, w) = w*a + (1-w)*b in one pass over the volume.
        reference = torch.lerp(s_b, s_f, w_f.to(s_f.dtype))
        target = torch.lerp(s_l, s_r, w_r.to(s_r.dtype))
        return reference, target


class AllWeighting(VolumeGenerator):
    """All-weighting: softmax weights over all four volumes, separately for reference and target.

    W_ref = softmax_cams(MLP_ref([S_f, S_r, S_b, S_l (, G_f, G_r, G_b, G_l)])), S_ref = sum_i W_ref,i S_i;
    likewise for the target with its own MLP. MLPs: 4C (+8 with grid embedding) -> C -> 4.

    Args:
        channels: C, channels of the spherical volumes.
        grid_embedding: also feed the four sweep grids to the MLPs.
    """

    def __init__(self, channels: int, grid_embedding: bool = False) -> None:
        super().__init__()
        self.channels = channels
        self.grid_embedding = grid_embedding
        in_channels = 4 * channels + (8 if grid_embedding else 0)
        self.reference_mapping = PointwiseMLP(in_channels, channels, NUM_CAMERAS)
        self.target_mapping = PointwiseMLP(in_channels, channels, NUM_CAMERAS)

    def weights(self, volumes: list[Tensor], grids: Tensor) -> tuple[Tensor, Tensor]:
        """(W_ref, W_tgt), each [B, 4, h, w, n], summing to 1 over the camera axis (dim 1)."""
        check_volumes(volumes)
        b, _, h, w, n = volumes[0].shape
        parts = [v.flatten(2) for v in volumes]
        if self.grid_embedding:
            parts += [grid_embedding_channels(grids, cam, volumes[0].dtype) for cam in range(NUM_CAMERAS)]
        w_ref = torch.softmax(self.reference_mapping(parts), dim=1).view(b, NUM_CAMERAS, h, w, n)
        w_tgt = torch.softmax(self.target_mapping(parts), dim=1).view(b, NUM_CAMERAS, h, w, n)
        return w_ref, w_tgt

    @staticmethod
    def _combine(volumes: list[Tensor], weights: Tensor) -> Tensor:
        out = volumes[0] * weights[:, :1].to(volumes[0].dtype)
        for i in range(1, NUM_CAMERAS):
            out = torch.addcmul(out, volumes[i], weights[:, i : i + 1].to(volumes[i].dtype))
        return out

    def forward(self, volumes: list[Tensor], grids: Tensor) -> tuple[Tensor, Tensor]:
        w_ref, w_tgt = self.weights(volumes, grids)
        return self._combine(volumes, w_ref), self._combine(volumes, w_tgt)
