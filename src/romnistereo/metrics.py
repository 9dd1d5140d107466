"""OmniMVS evaluation metrics (the official ``evalError``) as one torchmetrics Metric, and their console table."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor
from torchmetrics import Metric

METRIC_NAMES: tuple[str, ...] = (">1", ">3", ">5", "MAE", "RMS")


class OmniMVSMetrics(Metric):
    """Per-frame OmniMVS errors, averaged over frames.

    For each frame, as the official ``evalError``: valid' = valid & ~isnan(pred);
    error = |pred - gt| / N * 100 (percent of the N inverse-depth samples) on valid' pixels;
    ">1", ">3", ">5" = percent of valid' pixels with error above 1, 3, 5; MAE = mean error;
    RMS = sqrt(mean error^2) (mean and RMS skip NaN errors, as ``np.nanmean``). ``compute()`` returns the
    mean of the per-frame values over all frames seen (and over all processes: the states are sums with
    ``dist_reduce_fx='sum'``).

    Frames without any valid' pixel are skipped and not counted (the official code would produce NaN for
    them and poison the mean); if no frame was counted, every metric is NaN.

    States are float64 for parity with the official numpy evaluation.

    Args:
        num_invdepth: N, the number of inverse-depth samples of the full sweep (192 in the paper).
    """

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    def __init__(self, num_invdepth: int, **kwargs: object) -> None:
        super().__init__(**kwargs)
        self.num_invdepth = num_invdepth
        self.add_state("sums", default=torch.zeros(len(METRIC_NAMES), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("frames", default=torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    @staticmethod
    def _flat(x: Tensor) -> Tensor:
        if x.dim() == 4:
            if x.shape[1] != 1:
                raise ValueError(f"expected [B, 1, H, W] or [B, H, W], got {tuple(x.shape)}")
            x = x[:, 0]
        if x.dim() != 3:
            raise ValueError(f"expected [B, 1, H, W] or [B, H, W], got {tuple(x.shape)}")
        return x.flatten(1)

    def update(self, pred: Tensor, gt: Tensor, valid: Tensor) -> None:
        """pred, gt: inverse-depth index (full-sweep units, 0..N-1) [B, 1, H, W] or [B, H, W];
        valid: mask of the same shape (bool or 0/1)."""
        pred = self._flat(pred).double()
        gt = self._flat(gt).double()
        valid = self._flat(valid).bool() & ~torch.isnan(pred)
        count = valid.sum(1).double()  # [B]
        error = (pred - gt).abs() / self.num_invdepth * 100
        error = torch.where(valid, error, torch.full_like(error, float("nan")))
        e1 = (error > 1).sum(1) / count * 100
        e3 = (error > 3).sum(1) / count * 100
        e5 = (error > 5).sum(1) / count * 100
        mae = torch.nanmean(error, dim=1)
        rms = torch.sqrt(torch.nanmean(error**2, dim=1))
        per_frame = torch.stack([e1, e3, e5, mae, rms], dim=1)  # [B, 5]
        keep = count > 0
        self.sums += per_frame[keep].sum(0)
        self.frames += keep.sum()

    def compute(self) -> dict[str, Tensor]:
        """{">1", ">3", ">5", "MAE", "RMS"}: frame means (NaN when no frame was counted)."""
        means = self.sums / self.frames if self.frames > 0 else torch.full_like(self.sums, float("nan"))
        return {name: means[i] for i, name in enumerate(METRIC_NAMES)}


def metrics_table(results: Mapping[str, Mapping[str, float]], title: str = "metrics") -> str:
    """``{dataset: {metric: value}}`` as an aligned plain-text table, one row per dataset (values in %)."""
    header = ["dataset", *METRIC_NAMES]
    rows = [[name, *(f"{vals.get(k, float('nan')):.2f}" for k in METRIC_NAMES)] for name, vals in results.items()]
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    fmt = lambda r: "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths)))  # noqa: E731
    lines = [title, fmt(header), fmt(["-" * w for w in widths]), *(fmt(r) for r in rows)]
    return "\n".join(lines)
