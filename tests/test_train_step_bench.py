"""benchmarks/train_step.py: a run's training step, timed at every recompute level with the same losses."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import pytest

from romnistereo.training import run as train_run
from conftest import compose_tiny_train, load_benchmark


@pytest.fixture(scope="module")
def script() -> ModuleType:
    return load_benchmark("train_step")


def test_every_recompute_level_trains_the_same_losses(
        script: ModuleType, tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    cfg = compose_tiny_train(tiny_dataset().parent, tmp_path / "run", "trainer.max_steps=2", "test=false")
    run_dir = train_run.run(cfg)
    results = {level: script.measure(run_dir, steps=2, warmup=1, recompute=level) for level in ("none", "light")}
    for level, result in results.items():
        assert result["recompute"] == level
        assert len(result["losses"]) == 3
        assert 0 < result["min_s"] <= result["median_s"]
    # Recomputing in the backward pass changes what is kept, not what is computed: the same updates, bit for bit.
    assert results["none"]["losses"] == results["light"]["losses"]


def test_an_unknown_recompute_level_is_named(script: ModuleType, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="--recompute 'some'"):
        script.measure(tmp_path, recompute="some")
