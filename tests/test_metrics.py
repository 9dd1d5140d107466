"""OmniMVSMetrics against hand-computed values of the official evalError."""

from __future__ import annotations

import math

import pytest
import torch

from romnistereo.metrics import OmniMVSMetrics

NAN = float("nan")

# N = 100 so that error (percent of N) = |pred - gt| in index units.
# Frame 1: errors 0, 2, 5, 10 on 4 valid pixels.
PRED1, GT1, VALID1 = [[0.0, 2.0], [15.0, 20.0]], [[0.0, 0.0], [10.0, 10.0]], [[True, True], [True, True]]
FRAME1 = {">1": 75.0, ">3": 50.0, ">5": 25.0, "MAE": 17 / 4, "RMS": math.sqrt((0 + 4 + 25 + 100) / 4)}
# Frame 2: one NaN prediction (excluded), one invalid pixel; errors 1 and 4 remain.
PRED2, GT2, VALID2 = [[1.0, NAN], [4.0, 70.0]], [[0.0, 0.0], [0.0, 0.0]], [[True, True], [True, False]]
FRAME2 = {">1": 50.0, ">3": 50.0, ">5": 0.0, "MAE": 2.5, "RMS": math.sqrt((1 + 16) / 2)}


def batch(*frames: list) -> torch.Tensor:
    return torch.tensor(frames)


def assert_metrics(result: dict[str, torch.Tensor], expected: dict[str, float]) -> None:
    assert set(result) == {">1", ">3", ">5", "MAE", "RMS"}
    for k, v in expected.items():
        assert result[k].item() == pytest.approx(v, rel=1e-9, abs=1e-12), k


def test_two_frames_against_hand_computation() -> None:
    metric = OmniMVSMetrics(num_invdepth=100)
    metric.update(batch(PRED1, PRED2)[:, None], batch(GT1, GT2)[:, None], batch(VALID1, VALID2)[:, None])
    # The mean over frames (not over pixels: frame 2 has fewer valid pixels).
    assert_metrics(metric.compute(), {k: (FRAME1[k] + FRAME2[k]) / 2 for k in FRAME1})


def test_per_frame_values_and_accumulation() -> None:
    metric = OmniMVSMetrics(num_invdepth=100)
    metric.update(batch(PRED2), batch(GT2), batch(VALID2))  # [B, H, W] is accepted too
    assert_metrics(metric.compute(), FRAME2)
    metric.update(batch(PRED1), batch(GT1), batch(VALID1))
    assert_metrics(metric.compute(), {k: (FRAME1[k] + FRAME2[k]) / 2 for k in FRAME1})


def test_error_scales_with_num_invdepth() -> None:
    metric = OmniMVSMetrics(num_invdepth=50)
    metric.update(batch(PRED1), batch(GT1), batch(VALID1))
    assert metric.compute()["MAE"].item() == pytest.approx(2 * FRAME1["MAE"])


def test_frame_without_valid_pixel_is_skipped() -> None:
    metric = OmniMVSMetrics(num_invdepth=100)
    no_valid = [[False, False], [False, False]]
    all_nan = [[NAN, NAN], [NAN, NAN]]
    metric.update(batch(PRED1, PRED1, all_nan), batch(GT1, GT1, GT1), batch(VALID1, no_valid, VALID1))
    assert metric.frames.item() == 1
    assert_metrics(metric.compute(), FRAME1)


def test_no_frame_gives_nan() -> None:
    metric = OmniMVSMetrics(num_invdepth=100)
    with pytest.warns(UserWarning, match="before the ``update``"):
        result = metric.compute()
    assert all(math.isnan(v.item()) for v in result.values())
    metric.update(batch(PRED1), batch(GT1), torch.zeros(1, 2, 2, dtype=torch.bool))
    assert all(math.isnan(v.item()) for v in metric.compute().values())


def test_states_merge_by_sum() -> None:
    # What DDP's sync does with dist_reduce_fx='sum': two processes' states add up.
    a, b, both = OmniMVSMetrics(100), OmniMVSMetrics(100), OmniMVSMetrics(100)
    a.update(batch(PRED1), batch(GT1), batch(VALID1))
    b.update(batch(PRED2), batch(GT2), batch(VALID2))
    both.update(batch(PRED1, PRED2), batch(GT1, GT2), batch(VALID1, VALID2))
    a.merge_state(b)
    for k, v in both.compute().items():
        assert a.compute()[k].item() == pytest.approx(v.item())
    assert {getattr(fx, "__name__", fx) for fx in a._reductions.values()} == {"dim_zero_sum"}
