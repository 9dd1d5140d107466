"""Two-process DDP on the CPU (gloo) through the real console script."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import lightning as L
import pytest

from romnistereo.data.datamodule import OmniMVSDataModule
from romnistereo.training.module import RomniStereoModule

from conftest import TINY_EQUI, TINY_N


def test_ddp_cpu_two_processes_match_one_process(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    exe = shutil.which("romni-train") or str(Path(sys.executable).parent / "romni-train")
    if not Path(exe).exists():
        pytest.skip("the romni-train console script is not installed (pip install -e .)")
    root = tiny_dataset(frames=9, test=3).parent  # 3 test frames: uneven over 2 ranks on purpose
    run_dir = tmp_path / "ddp_run"
    cmd = [
        exe, "trainer=ddp_cpu", "trainer.devices=2", "data=omnithings", f"paths.data_root={root}",
        "data.train_sets=[tiny]", "data.test_sets=[tiny]", f"data.equirect_size=[{TINY_EQUI[0]},{TINY_EQUI[1]}]",
        f"data.num_invdepth={TINY_N}", "data.num_workers=0", "data.augment=false", "data.val_fraction=0.2",
        "model.iters=2", "trainer.max_epochs=1", "logger=csv", "callbacks=minimal",
        "trainer.enable_model_summary=false", f"hydra.run.dir={run_dir}",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=os.environ.copy())
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert f"run folder: {run_dir}" in proc.stdout
    ddp_metrics = json.loads((run_dir / "metrics.json").read_text())["tiny"]

    module = RomniStereoModule.load_from_checkpoint(run_dir / "checkpoints" / "last.ckpt")
    dm = OmniMVSDataModule(root, ["tiny"], ["tiny"], equirect_size=TINY_EQUI, num_invdepth=TINY_N, num_workers=0)
    L.Trainer(logger=False, enable_progress_bar=False, enable_model_summary=False).test(module, datamodule=dm)
    for key, value in ddp_metrics.items():
        assert module.test_results["tiny"][key] == pytest.approx(value, abs=1e-5), key
