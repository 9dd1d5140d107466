"""benchmarks/generator_weights.py: every generator's per-camera weights rebuild its volumes, and the statistics
are those of a hand computation."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import pytest
import torch

from romnistereo.model.generators import AllWeighting, Interleaving, OppositeAdaptive, VolumeGenerator
from romnistereo.training import run as train_run
from conftest import compose_tiny_train, load_benchmark


@pytest.fixture(scope="module")
def script() -> ModuleType:
    return load_benchmark("generator_weights")


@pytest.mark.parametrize("generator", [Interleaving(3), OppositeAdaptive(3, grid_embedding=True),
                                       OppositeAdaptive(3, grid_embedding=False), AllWeighting(3)],
                         ids=["interleaving", "opposite_grid", "opposite", "all_weighting"])
def test_camera_weights_rebuild_the_generators_volumes(script: ModuleType, generator: VolumeGenerator) -> None:
    torch.manual_seed(0)
    volumes = [torch.randn(2, 3, 4, 8, 5) for _ in range(4)]
    grids = torch.rand(4, 4, 8, 5, 2) * 2 - 1
    reference, target = generator(volumes, grids)
    w_ref, w_tgt = script.camera_weights(generator, volumes, grids)
    assert w_ref.shape == w_tgt.shape == (2, 4, 4, 8, 5)
    torch.testing.assert_close(w_ref.sum(1), torch.ones(2, 4, 8, 5))
    torch.testing.assert_close(sum(w_ref[:, i : i + 1] * v for i, v in enumerate(volumes)), reference)
    torch.testing.assert_close(sum(w_tgt[:, i : i + 1] * v for i, v in enumerate(volumes)), target)


def test_weight_statistics_match_a_hand_computation(script: ModuleType) -> None:
    # Two sphere points (the last axis); the right camera does not see the first one.
    w_ref = torch.tensor([[0.6, 0.4, 0.0, 0.0], [0.1, 0.1, 0.7, 0.1]]).T.reshape(1, 4, 1, 1, 2)
    w_tgt = torch.tensor([[0.0, 0.0, 0.2, 0.8], [0.0, 0.1, 0.9, 0.0]]).T.reshape(1, 4, 1, 1, 2)
    visible = torch.ones(4, 1, 1, 2, dtype=torch.bool)
    visible[1, 0, 0, 0] = False
    stats = script.weight_statistics(w_ref, w_tgt, visible)
    assert stats["weight_on_unseen_ref"] == pytest.approx((0.4 + 0.0) / 2)
    assert stats["weight_on_unseen_tgt"] == pytest.approx(0.0)
    assert stats["max_weight_ref"] == pytest.approx((0.6 + 0.7) / 2)
    assert stats["max_weight_tgt"] == pytest.approx((0.8 + 0.9) / 2)
    assert stats["shared_weight"] == pytest.approx((0.0 + (0.0 + 0.1 + 0.7 + 0.0)) / 2)
    assert stats["same_camera"] == pytest.approx(0.5)  # the second point: back in both
    assert stats["argmax_share_ref"] == pytest.approx({"front": 0.5, "right": 0.0, "back": 0.5, "left": 0.0})
    assert stats["argmax_share_tgt"] == pytest.approx({"front": 0.0, "right": 0.0, "back": 0.5, "left": 0.5})


def test_a_runs_opposite_weighting_never_takes_both_volumes_from_one_camera(
        script: ModuleType, tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    cfg = compose_tiny_train(tiny_dataset().parent, tmp_path / "run", "trainer.max_steps=2", "test=false")
    run_dir = train_run.run(cfg)
    stats = script.measure(run_dir, "last", 1, None)["tiny"]
    assert stats["shared_weight"] == 0.0
    assert stats["same_camera"] == 0.0  # the reference comes from front/back, the target from right/left
    assert stats["argmax_share_ref"]["right"] == stats["argmax_share_ref"]["left"] == 0.0
    assert 0.5 <= stats["max_weight_ref"] <= 1.0
    assert 0.0 <= stats["weight_on_unseen_ref"] <= 1.0

    with pytest.raises(SystemExit, match="nope.ckpt: no such checkpoint"):
        script.measure(run_dir, "nope", 1, None)
