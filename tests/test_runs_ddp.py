"""DDP that does not hang: non-finite-loss skipping decided by all ranks (with and without fp16-mixed's gradient
scaler), freeze_bn freezing SyncBatchNorm."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import lightning as L
import pytest
import torch
import yaml
from torch import nn

TESTS = Path(__file__).resolve().parent


class NaNOnRank(L.Callback):
    """Make one rank's batch NaN at one batch index, so that only that rank's loss is non-finite."""

    def __init__(self, rank: int = 1, batch_idx: int = 1) -> None:
        self.rank = rank
        self.batch_idx = batch_idx

    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch: dict,
                             batch_idx: int) -> None:
        if trainer.global_rank == self.rank and batch_idx == self.batch_idx:
            batch["images"][:] = float("nan")


class CPUGradScaler(L.Callback):
    """fp16-mixed's gradient scaler on the CPU: romni-train refuses precision=fp16-mixed there (the model's fp16
    autocast is CUDA only), so this gives a CPU run the trainer's precision plugin with a real GradScaler."""

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        from romnistereo.training.precision import precision_plugin

        trainer.strategy.precision_plugin = precision_plugin("16-mixed", "cpu")


class WeightTrace(L.Callback):
    """Append ``{"batch": i, "sha": <sha256 of every parameter>}`` per training batch (rank 0) to a JSON-lines
    file: which batches changed the weights."""

    def __init__(self, path: str) -> None:
        self.path = path

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: object, batch: dict,
                           batch_idx: int) -> None:
        if trainer.global_rank == 0:
            digest = hashlib.sha256()
            for p in pl_module.parameters():
                digest.update(p.detach().float().cpu().numpy().tobytes())
            with open(self.path, "a") as f:
                f.write(json.dumps({"batch": batch_idx, "sha": digest.hexdigest()}) + "\n")


def weight_changes(path: Path) -> list[bool]:
    """Per traced batch after the first: whether it changed the weights (``WeightTrace``'s file)."""
    shas = [json.loads(line)["sha"] for line in path.read_text().splitlines()]
    return [a != b for a, b in zip(shas, shas[1:])]


def _skip_run_command(exe: str, root: Path, run_dir: Path, *extra: str) -> list[str]:
    """Two gloo ranks on the tiny dataset, one epoch, ``module.nonfinite_loss=skip``, a NaN injected on rank 1."""
    from conftest import TINY_EQUI, TINY_N

    return [
        exe, "trainer=ddp_cpu", "trainer.devices=2", "data=omnithings", f"paths.data_root={root}",
        "data.train_sets=[tiny]", "data.test_sets=[tiny]", f"data.equirect_size=[{TINY_EQUI[0]},{TINY_EQUI[1]}]",
        f"data.num_invdepth={TINY_N}", "data.num_workers=0", "data.augment=false", "data.val_fraction=0.2",
        "model.iters=2", "trainer.max_epochs=1", "trainer.max_time=null", "logger=csv", "callbacks=minimal",
        "module.nonfinite_loss=skip", "test=false", "trainer.enable_model_summary=false",
        "+callbacks.nan._target_=test_runs_ddp.NaNOnRank",
        *extra, f"hydra.run.dir={run_dir}",
    ]


def test_one_rank_nonfinite_skips_on_every_rank(tiny_dataset: Callable[..., Path],
                                                                    tmp_path: Path) -> None:
    exe = shutil.which("romni-train") or str(Path(sys.executable).parent / "romni-train")
    if not Path(exe).exists():
        pytest.fail("the romni-train console script is not installed (pip install -e .)")
    root = tiny_dataset(frames=12, test=2).parent  # 10 train frames: 8 train + 2 val -> 4 steps per rank
    run_dir = tmp_path / "ddp_run"
    cmd = _skip_run_command(exe, root, run_dir)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(TESTS), os.environ.get("PYTHONPATH", "")]))}
    # Without the joint decision rank 0 would wait in the gradient all-reduce for the 10-minute timeout.
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-4000:]
    assert "skipping the update on every rank: non-finite training loss nan" in out
    ckpt = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["global_step"] == 4  # 4 batches per rank: the skipped one counts as a step without an update
    # One update was dropped: AdamW's per-parameter step count is the 3 updates made.
    assert {int(s["step"]) for s in ckpt["optimizer_states"][0]["state"].values()} == {3}
    # The record of the two processes as the trainer ran them: 2 frames per step (gloo DDP, no BatchNorm sync).
    recipe = yaml.safe_load((run_dir / "config.yaml").read_text())["recipe"]
    assert recipe["batch"] == {"per_device": 1, "world_size": 2, "accumulate_grad_batches": 1, "global": 2,
                               "paper": 1}
    assert {"batch", "world size"} <= set(recipe["deviations"]) and "batchnorm" not in recipe["deviations"]


def test_fp16_scaler_skip_on_every_rank_keeps_training(tiny_dataset: Callable[..., Path],
                                                          tmp_path: Path) -> None:
    """Under fp16-mixed's GradScaler, a step skipped on every rank leaves the scaler ready for the next step: no
    "unscale_() has already been called" at the step after the skip, and the scale backs off once."""
    exe = shutil.which("romni-train") or str(Path(sys.executable).parent / "romni-train")
    root = tiny_dataset(frames=12, test=2).parent  # 4 steps per rank
    run_dir, trace = tmp_path / "ddp_run", tmp_path / "weights.jsonl"
    cmd = _skip_run_command(exe, root, run_dir, "+callbacks.scaler._target_=test_runs_ddp.CPUGradScaler",
                            "+callbacks.trace._target_=test_runs_ddp.WeightTrace", f"+callbacks.trace.path={trace}")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(TESTS), os.environ.get("PYTHONPATH", "")]))}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-4000:]
    assert "skipping the update on every rank: non-finite training loss nan" in out
    assert weight_changes(trace) == [False, True, True]  # batch 1 (NaN on rank 1) kept the weights of batch 0
    ckpt = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["global_step"] == 4
    assert {int(s["step"]) for s in ckpt["optimizer_states"][0]["state"].values()} == {3}  # 3 AdamW updates
    scaler = ckpt["RegionalMixedPrecision"]
    assert scaler["scale"] == 2.0 ** 16 * scaler["backoff_factor"]  # GradScaler's initial scale, backed off once


def test_freeze_bn_freezes_sync_batchnorm() -> None:
    from hydra import compose, initialize_config_dir

    from romnistereo.training.module import RomniStereoModule

    from conftest import CONF, TINY_N

    with initialize_config_dir(str(CONF), version_base="1.3"):
        cfg = compose("train", overrides=[f"data.num_invdepth={TINY_N}", "model.iters=2"])
    module = nn.SyncBatchNorm.convert_sync_batchnorm(RomniStereoModule(net=cfg.model, freeze_bn=True))
    sync = [m for m in module.modules() if isinstance(m, nn.SyncBatchNorm)]
    assert sync and not [m for m in module.modules() if isinstance(m, nn.BatchNorm2d)]
    module.train()
    # What Lightning calls at every training epoch's start; under trainer.sync_batchnorm (conf/trainer/ddp.yaml)
    # the module's BatchNorms are SyncBatchNorm by then (DDP refuses SyncBatchNorm on the CPU, so no run here).
    module.on_train_epoch_start()
    assert not any(m.training for m in sync)
