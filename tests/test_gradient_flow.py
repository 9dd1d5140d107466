"""benchmarks/gradient_flow.py: it tells a run whose ConvGRU gates saturated from a healthy one."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import pytest
import torch

from romnistereo.training import run as train_run
from conftest import compose_tiny_train, load_benchmark


@pytest.fixture(scope="module")
def script() -> ModuleType:
    return load_benchmark("gradient_flow")


def test_saturated_gates_show_as_large_preactivations_and_no_gradient(
        script: ModuleType, tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    cfg = compose_tiny_train(tiny_dataset().parent, tmp_path / "run", "trainer.max_steps=2", "test=false")
    run_dir = train_run.run(cfg)
    # The same network with every gate's bias at 1e4: each sigmoid / tanh is saturated at every pixel, whatever
    # its input (scaling the weights instead leaves the pixels whose input is near zero unsaturated).
    ckpt = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    for key in list(ckpt["state_dict"]):
        if ".update_block.gru.conv" in key and key.endswith("bias"):
            ckpt["state_dict"][key] = torch.full_like(ckpt["state_dict"][key], 1e4)
    torch.save(ckpt, run_dir / "checkpoints" / "saturated.ckpt")

    healthy = script.measure(run_dir, "last", 1, None)
    saturated = script.measure(run_dir, "saturated", 1, None)
    assert set(healthy["gate_mean_abs_preactivation"]) == {"convz", "convr", "convq"}
    for gate, value in saturated["gate_mean_abs_preactivation"].items():
        assert value > 100 * healthy["gate_mean_abs_preactivation"][gate], gate
    assert healthy["grad_norm"]["update_block.gru"] > 0
    assert saturated["grad_norm"]["update_block.gru"] < 0.1 * healthy["grad_norm"]["update_block.gru"]
    assert saturated["grad_norm"]["update_block.depth_head"] > 0  # the head after the GRU still learns

    with pytest.raises(SystemExit, match="nope.ckpt: no such checkpoint"):
        script.measure(run_dir, "nope", 1, None)
