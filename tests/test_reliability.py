"""Faults and long runs: SIGKILL and resume, atomic checkpoints and caches, determinism, failing DDP ranks."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from romnistereo.geometry import SweepSpec, load_or_build_sweep_grids
from romnistereo.training.checkpoint_io import AtomicCheckpointIO

from conftest import TINY_EQUI, TINY_N, compose_tiny_train as compose_train, tiny_rig

HELPERS = Path(__file__).resolve().parent / "helpers"


def _train_cmd(root: Path, run_dir: Path, *extra: str) -> list[str]:
    exe = shutil.which("romni-train") or str(Path(sys.executable).parent / "romni-train")
    if not Path(exe).exists():
        pytest.skip("the romni-train console script is not installed (pip install -e .)")
    return [
        exe, "data=omnithings", f"paths.data_root={root}", "data.train_sets=[tiny]", "data.test_sets=[tiny]",
        f"data.equirect_size=[{TINY_EQUI[0]},{TINY_EQUI[1]}]", f"data.num_invdepth={TINY_N}", "data.num_workers=0",
        "data.augment=false", "data.val_fraction=0.2", "model.iters=2", "logger=csv", "callbacks=minimal",
        "callbacks.last_checkpoint.every_n_train_steps=2", "trainer.enable_model_summary=false",
        f"hydra.run.dir={run_dir}", *extra,
    ]


def _env() -> dict[str, str]:
    env = os.environ.copy()
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(HELPERS), env.get("PYTHONPATH", "")]))
    return env


def test_sigkill_mid_run_then_resume_finishes(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    root = tiny_dataset(frames=12, test=2).parent  # 10 train frames: 8 train + 2 val -> 8 steps per epoch
    run_dir = tmp_path / "run"
    cmd = _train_cmd(root, run_dir, "trainer.max_epochs=3", "+callbacks.slow._target_=faults.SlowSteps",
                     "+callbacks.slow.seconds=0.3")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=_env())
    last = run_dir / "checkpoints" / "last.ckpt"
    deadline = time.monotonic() + 180
    while not last.exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)
    assert last.exists(), "the run never wrote last.ckpt"
    time.sleep(1.0)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    killed_at = torch.load(last, map_location="cpu", weights_only=False)["global_step"]
    assert 0 < killed_at < 24
    done = subprocess.run(_train_cmd(root, run_dir, "trainer.max_epochs=3", f"resume={run_dir}"),
                          capture_output=True, text=True, timeout=300, env=_env())
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    final = torch.load(last, map_location="cpu", weights_only=False)
    assert final["global_step"] == 24 and final["epoch"] == 2
    assert json.loads((run_dir / "metrics.json").read_text())["tiny"]["MAE"] >= 0


def test_failed_save_keeps_the_previous_checkpoint(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    io = AtomicCheckpointIO()
    target = tmp_path / "checkpoints" / "last.ckpt"
    io.save_checkpoint({"step": 1, "weights": torch.ones(3)}, target)
    good = target.read_bytes()

    def dies_half_way(obj: object, f: object, *args: object, **kwargs: object) -> None:
        f.write(b"partial bytes of a checkpoint")  # type: ignore[attr-defined]
        raise KeyboardInterrupt("killed during the save")

    monkeypatch.setattr(torch, "save", dies_half_way)
    with pytest.raises(KeyboardInterrupt):
        io.save_checkpoint({"step": 2}, target)
    assert target.read_bytes() == good
    assert [p.name for p in target.parent.iterdir()] == ["last.ckpt"]  # no temporary left behind


def _build_grids(cache: str, out: str) -> None:
    spec = SweepSpec(equirect_size=(16, 64), num_invdepth=32)
    np.save(out, load_or_build_sweep_grids(tiny_rig(), spec, cache).numpy())


def test_two_processes_share_the_grid_cache_safely(tmp_path: Path) -> None:
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_build_grids, args=(str(tmp_path / "cache"), str(tmp_path / f"g{i}.npy")))
             for i in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
        assert p.exitcode == 0
    a, b = np.load(tmp_path / "g0.npy"), np.load(tmp_path / "g1.npy")
    assert np.array_equal(a, b)
    files = list((tmp_path / "cache" / "sweep_grids").iterdir())
    assert len(files) == 1 and files[0].suffix == ".npy"
    assert np.array_equal(np.load(files[0]), a)


def _first_epoch_losses(run_dir: Path) -> list[str]:
    import csv

    with open(run_dir / "csv" / "metrics.csv") as f:
        return [row["train/loss"] for row in csv.DictReader(f) if row.get("train/loss")]


def test_same_seed_same_first_epoch_losses(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    from romnistereo.training import run as train_run

    root = tiny_dataset(frames=8, test=2).parent
    runs = [train_run.run(compose_train(root, tmp_path / f"run{i}", "trainer.max_epochs=1", "test=false",
                                        "trainer.log_every_n_steps=1", "data.augment=true", "seed=7"))
            for i in range(2)]
    first, second = (_first_epoch_losses(r) for r in runs)
    assert first and first == second
    other = train_run.run(compose_train(root, tmp_path / "run_other_seed", "trainer.max_epochs=1", "test=false",
                                        "trainer.log_every_n_steps=1", "data.augment=true", "seed=8"))
    assert _first_epoch_losses(other) != first


def test_a_failing_ddp_rank_fails_the_whole_job(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    root = tiny_dataset(frames=9, test=3).parent
    cmd = _train_cmd(root, tmp_path / "ddp", "trainer=ddp_cpu", "trainer.devices=2", "trainer.max_epochs=2",
                     "+callbacks.crash._target_=faults.CrashOnRank", "+callbacks.crash.rank=1",
                     "+callbacks.crash.step=1")
    start = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=_env())
    assert proc.returncode != 0
    assert "injected failure on rank 1" in proc.stdout + proc.stderr
    assert time.monotonic() - start < 200


def test_init_from_another_architecture_names_the_keys(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    from romnistereo.model.official import CheckpointMismatchError
    from romnistereo.training import run as train_run

    root = tiny_dataset().parent
    parent = train_run.run(compose_train(root, tmp_path / "c4", "trainer.max_epochs=1", "test=false",
                                       "model.base_channel=4"))
    with pytest.raises(CheckpointMismatchError, match=r"mis-shaped keys .*encoder") as err:
        train_run.run(compose_train(root, tmp_path / "c8", f"init_from={parent}", "model.base_channel=8"))
    assert str(parent / "checkpoints" / "last.ckpt") in str(err.value)
    assert not (tmp_path / "c8" / "checkpoints").exists()  # failed before any training
