"""Sequence loss over the recurrent predictions (paper Sec. III-D; RAFT-Stereo's)."""

from __future__ import annotations

import torch
from torch import Tensor


def sequence_loss(predictions: list[Tensor], gt: Tensor, valid: Tensor, gamma: float = 0.9) -> Tensor:
    """Exponentially weighted L1 over all iterations' predictions.

    L = sum_i g^(M-i-1) * mean_{valid} |pred_i - gt|, with g = gamma^(15/M) (M = number of predictions),
    so the weighting is consistent for any number of iterations, as in the official code. The mean is
    over all valid pixels of the batch.

    Args:
        predictions: M tensors [B, 1, H, W], inverse-depth index in full-sweep units (0..N-1).
        gt: [B, 1, H, W] or [B, H, W] ground-truth index (any value, even NaN/inf, where not valid).
        valid: bool (or 0/1) mask of gt's shape.
        gamma: the base decay 0.9.

    Returns:
        Scalar loss. A batch without any valid pixel gives 0 (not NaN, as the official code would),
        still connected to the predictions' graph so that ``backward()`` works (with zero gradients).
    """
    if len(predictions) < 1:
        raise ValueError("sequence_loss needs at least one prediction")
    valid = valid.bool()
    if gt.dim() == predictions[0].dim() - 1:
        gt, valid = gt.unsqueeze(1), valid.unsqueeze(1)
    if gt.shape != predictions[0].shape or valid.shape != gt.shape:
        raise ValueError(
            f"prediction {tuple(predictions[0].shape)}, gt {tuple(gt.shape)} and valid {tuple(valid.shape)} must match"
        )
    n_valid = valid.sum().clamp(min=1)
    m = len(predictions)
    adjusted = gamma ** (15 / m)
    loss = predictions[0].new_zeros(())
    for i, pred in enumerate(predictions):
        # Mask before abs so that non-finite gt outside the mask cannot poison the gradient.
        diff = torch.where(valid, pred - gt, torch.zeros_like(pred))
        loss = loss + adjusted ** (m - i - 1) * diff.abs().sum() / n_valid
    return loss
