"""The GPU tier (marker ``cuda``): training on a CUDA device, every volume generator and context with both
backends, mixed precision, and DDP over two GPUs. Skipped without CUDA; ``benchmarks/gpu_check.sh`` runs them.

Every case trains on the tiny dataset of ``conftest.py`` (24x32 fisheyes, 8x32 panorama, N=16), so the tier
measures that the CUDA code paths run, not speed.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from romnistereo.training import run as train_run

from conftest import TINY_EQUI, TINY_N, compose_tiny_train

pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device (torch.cuda.is_available() is False)"),
]

#: (id, overrides): every volume generator with the adaptive context, and the zero context.
NETWORKS = [
    ("interleaving", ["model/volume_generator=interleaving"]),
    ("all_weighting", ["model/volume_generator=all_weighting"]),
    ("opposite_adaptive_ge", ["model/volume_generator=opposite_adaptive",
                              "model.volume_generator.grid_embedding=true"]),
    ("opposite_adaptive", ["model/volume_generator=opposite_adaptive", "model.volume_generator.grid_embedding=false"]),
    ("zero_context", ["model/context=zero"]),
]

GPU_RUN = ["trainer=gpu", "trainer.max_steps=2", "trainer.log_every_n_steps=1", "test=false"]


def _train_losses(run_dir: Path) -> list[float]:
    """The logged ``train/loss`` values of a run (its CSV logger's metrics.csv files)."""
    losses = []
    for path in sorted(run_dir.glob("csv/**/metrics.csv")):
        with path.open() as f:
            losses += [float(row["train/loss"]) for row in csv.DictReader(f) if row.get("train/loss")]
    return losses


@pytest.mark.parametrize("backend", ["auto", "reference"])
@pytest.mark.parametrize("network", [n[1] for n in NETWORKS], ids=[n[0] for n in NETWORKS])
def test_training_steps_on_cuda(tiny_dataset: Callable[..., Path], tmp_path: Path, network: list[str],
                                backend: str) -> None:
    cfg = compose_tiny_train(tiny_dataset().parent, tmp_path / "run", *GPU_RUN, f"model.backend={backend}", *network)
    run_dir = train_run.run(cfg)
    losses = _train_losses(run_dir)
    assert len(losses) == 2 and all(math.isfinite(v) for v in losses), losses
    timing = json.loads((run_dir / "timing.json").read_text())
    assert timing["backend"] == backend
    # No acceleration of romnistereo.accel supports CUDA: both backends run the plain network there.
    assert timing["accelerations"] == []
    ckpt = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["global_step"] == 2


def test_lightning_16_mixed_on_cuda(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    """Lightning's own ``precision="16-mixed"`` (autocast of the whole step and a GradScaler) trains the network."""
    import lightning as L

    from romnistereo.data.datamodule import OmniMVSDataModule
    from romnistereo.training.module import RomniStereoModule

    cfg = compose_tiny_train(tiny_dataset().parent, tmp_path / "run", *GPU_RUN)
    dm = OmniMVSDataModule(tiny_dataset().parent, ["tiny"], ["tiny"], equirect_size=TINY_EQUI, num_invdepth=TINY_N,
                           augment=False, num_workers=0)
    module = RomniStereoModule(net=cfg.model, train_iters=2, eval_iters=2)
    trainer = L.Trainer(accelerator="gpu", devices=1, precision="16-mixed", max_steps=2, logger=False,
                        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                        limit_val_batches=0)
    trainer.fit(module, datamodule=dm)
    assert trainer.global_step == 2
    assert math.isfinite(float(trainer.callback_metrics["train/loss"]))
    assert trainer.precision_plugin.scaler is not None  # the gradient scaler of fp16 training
    assert all(torch.isfinite(p).all() for p in module.parameters())


def test_fp16_mixed_precision_key_on_cuda(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    """The run's precision key as the official training ran: fp16 autocast with a gradient scaler."""
    cfg = compose_tiny_train(tiny_dataset().parent, tmp_path / "run", *GPU_RUN, "precision=fp16-mixed")
    run_dir = train_run.run(cfg)
    losses = _train_losses(run_dir)
    assert len(losses) == 2 and all(math.isfinite(v) for v in losses), losses
    import yaml

    saved = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert saved["trainer"]["precision"] == "16-mixed" and saved["model"]["mixed_precision"] is True


def test_fp16_mixed_survives_a_skipped_step_on_cuda(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    """precision=fp16-mixed with module.nonfinite_loss=skip through romni-train's trainer: the NaN step keeps the
    weights, the gradient scaler backs off once, and the steps after it train."""
    from test_runs_ddp import weight_changes

    trace = tmp_path / "weights.jsonl"
    cfg = compose_tiny_train(tiny_dataset().parent, tmp_path / "run", "trainer=gpu", "trainer.max_steps=3",
                             "trainer.log_every_n_steps=1", "test=false", "precision=fp16-mixed",
                             "module.nonfinite_loss=skip", "+callbacks.nan._target_=test_runs_ddp.NaNOnRank",
                             "+callbacks.nan.rank=0", "+callbacks.trace._target_=test_runs_ddp.WeightTrace",
                             f"+callbacks.trace.path={trace}")
    with pytest.warns(UserWarning, match="skipping the update: non-finite training loss nan at global step 1"):
        run_dir = train_run.run(cfg)
    assert weight_changes(trace) == [False, True]  # batch 1 (NaN) kept batch 0's weights, batch 2 trained
    ckpt = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["global_step"] == 3
    assert {int(s["step"]) for s in ckpt["optimizer_states"][0]["state"].values()} == {2}  # 2 AdamW updates
    scaler = ckpt["RegionalMixedPrecision"]
    # GradScaler's initial scale, backed off once (a genuine fp16 overflow in the other steps would halve it again).
    assert scaler["scale"] <= 2.0 ** 16 * scaler["backoff_factor"]


@pytest.mark.skipif(torch.cuda.device_count() < 2, reason="DDP over GPUs needs two CUDA devices")
def test_ddp_on_two_gpus(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    exe = shutil.which("romni-train") or str(Path(sys.executable).parent / "romni-train")
    root = tiny_dataset(frames=9, test=3).parent
    run_dir = tmp_path / "ddp_run"
    cmd = [
        exe, "trainer=ddp", "trainer.devices=2", "data=omnithings", f"paths.data_root={root}",
        "data.train_sets=[tiny]", "data.test_sets=[tiny]", f"data.equirect_size=[{TINY_EQUI[0]},{TINY_EQUI[1]}]",
        f"data.num_invdepth={TINY_N}", "data.num_workers=0", "data.augment=false", "model.iters=2",
        "trainer.max_epochs=1", "logger=csv", "callbacks=minimal", "trainer.enable_model_summary=false",
        f"hydra.run.dir={run_dir}",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=os.environ.copy())
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert (run_dir / "checkpoints" / "last.ckpt").is_file()
    metrics = json.loads((run_dir / "metrics.json").read_text())["tiny"]
    assert all(math.isfinite(float(v)) for v in metrics.values()), metrics
