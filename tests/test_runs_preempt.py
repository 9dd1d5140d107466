"""Preemptible runs: a SLURM job signalled before its time limit saves, is requeued and continues in its own run
folder; ``resume=`` takes a run folder's newest checkpoint by step."""

from __future__ import annotations

import csv
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from romnistereo.training.lineage import RunFolderError, newest_checkpoint

from conftest import TINY_EQUI, TINY_N

HELPERS = Path(__file__).resolve().parent / "helpers"
JOB_ID = "4242"


def _exe() -> str:
    exe = shutil.which("romni-train") or str(Path(sys.executable).parent / "romni-train")
    if not Path(exe).exists():
        pytest.fail("the romni-train console script is not installed (pip install -e .)")
    return exe


def _slurm_env(tmp_path: Path, restarts: int) -> dict[str, str]:
    """What a SLURM batch task of one process sees (what Lightning's SLURMEnvironment reads), with a stub
    ``scontrol`` that records the requeue and then kills the job, as SLURM does after a requeue."""
    stub = tmp_path / "bin"
    stub.mkdir(exist_ok=True)
    (stub / "scontrol").write_text(f'#!/bin/sh\necho "$@" >> {tmp_path / "requeued.txt"}\nkill -9 $PPID\n')
    (stub / "scontrol").chmod(0o755)
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLURM_")}
    env.update({"SLURM_JOB_ID": JOB_ID, "SLURM_JOB_NAME": "romni-train", "SLURM_NTASKS": "1",
                "SLURM_NTASKS_PER_NODE": "1", "SLURM_PROCID": "0", "SLURM_LOCALID": "0", "SLURM_NODEID": "0",
                "SLURM_NODELIST": "localhost", "PATH": f"{stub}{os.pathsep}{env['PATH']}",
                "PYTHONPATH": os.pathsep.join(filter(None, [str(HELPERS), env.get("PYTHONPATH", "")]))})
    if restarts:
        env["SLURM_RESTART_COUNT"] = str(restarts)
    return env


def _logged_steps(path: Path) -> list[int]:
    with path.open() as f:
        return sorted({int(row["step"]) for row in csv.DictReader(f) if row.get("train/loss")})


@pytest.mark.slow
def test_slurm_requeue_continues_in_its_own_folder(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    root = tiny_dataset(frames=12, test=2).parent  # 10 train frames: 8 train + 2 val -> 8 steps per epoch
    cmd = [_exe(), "data=omnithings", f"paths.data_root={root}", "data.train_sets=[tiny]", "data.test_sets=[tiny]",
           f"data.equirect_size=[{TINY_EQUI[0]},{TINY_EQUI[1]}]", f"data.num_invdepth={TINY_N}",
           "data.num_workers=0", "data.augment=false", "data.val_fraction=0.2", "model.iters=2",
           "model.base_channel=4", "trainer.max_epochs=3", "trainer.max_time=null", "trainer.log_every_n_steps=1",
           "checkpoint_every_n_steps=4", "logger=csv", "callbacks=minimal", "trainer.enable_model_summary=false",
           "+callbacks.slow._target_=faults.SlowSteps", "+callbacks.slow.seconds=0.3"]
    run_dir = Path(os.environ["ROMNI_RUNS_DIR"]) / "train" / f"slurm_{JOB_ID}"
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=_slurm_env(tmp_path, 0))
    last = run_dir / "checkpoints" / "last.ckpt"
    deadline = time.monotonic() + 180
    while not last.exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.1)
    assert last.exists(), "the run never wrote last.ckpt: " + (proc.stdout.read() if proc.poll() is not None else "")
    time.sleep(1.0)  # a few steps past that checkpoint: the requeue's save must be newer
    proc.send_signal(signal.SIGUSR1)
    output = proc.communicate(timeout=60)[0]
    assert proc.returncode == -signal.SIGKILL, output[-3000:]  # the stub scontrol killed it, as SLURM would
    assert (tmp_path / "requeued.txt").read_text().split() == ["requeue", JOB_ID]
    saved_at = torch.load(run_dir / "checkpoints" / "requeue.ckpt", map_location="cpu",
                          weights_only=False)["global_step"]
    assert torch.load(last, map_location="cpu", weights_only=False)["global_step"] < saved_at < 24
    first_part = _logged_steps(run_dir / "csv" / "metrics.csv")

    # The requeued job: the same command, SLURM_RESTART_COUNT=1; no resume= and no refusal of the used folder.
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=_slurm_env(tmp_path, 1))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert f"run folder: {run_dir}" in done.stdout
    final = torch.load(last, map_location="cpu", weights_only=False)
    assert final["global_step"] == 24 and final["epoch"] == 2
    second_part = _logged_steps(run_dir / "csv" / "requeue_1" / "metrics.csv")
    # Steps 0 .. saved_at - 1 are in the requeue's save; the requeued job trained exactly the rest, once each.
    assert second_part == list(range(saved_at, 24))
    # The first part logged every step up to the save (saved at a batch end: its log row is written too).
    assert first_part == list(range(saved_at))
    assert (run_dir / "metrics.json").is_file()


def _fake_ckpt(path: Path, step: int) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"global_step": step, "state_dict": {}}, path)
    return path


def test_resume_takes_the_newest_checkpoint_by_step(tmp_path: Path) -> None:
    run = tmp_path / "run"
    _fake_ckpt(run / "checkpoints" / "epoch002.ckpt", 24)
    _fake_ckpt(run / "checkpoints" / "last.ckpt", 30)
    time.sleep(0.01)
    _fake_ckpt(run / "checkpoints" / "epoch001.ckpt", 16)  # written last, but older by step
    assert newest_checkpoint(run).name == "last.ckpt"
    newest = _fake_ckpt(run / "hpc_ckpt_1.ckpt", 33)  # a requeue's save beside the run's checkpoints
    assert newest_checkpoint(run) == newest.resolve()
    (run / "checkpoints" / "broken.ckpt").write_bytes(b"half-written")  # never wins, never fails the lookup
    assert newest_checkpoint(run) == newest.resolve()
    assert newest_checkpoint(run / "checkpoints" / "epoch001.ckpt").name == "epoch001.ckpt"  # a file: as given
    with pytest.raises(RunFolderError, match="no checkpoint found"):
        newest_checkpoint(tmp_path / "empty" if (tmp_path / "empty").mkdir() is None else tmp_path)


@pytest.mark.slow
def test_sigkilled_run_resumes_from_its_newest_checkpoint(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    root = tiny_dataset(frames=12, test=2).parent
    run_dir = tmp_path / "run"
    cmd = [_exe(), "data=omnithings", f"paths.data_root={root}", "data.train_sets=[tiny]", "data.test_sets=[tiny]",
           f"data.equirect_size=[{TINY_EQUI[0]},{TINY_EQUI[1]}]", f"data.num_invdepth={TINY_N}",
           "data.num_workers=0", "data.augment=false", "data.val_fraction=0.2", "model.iters=2",
           "model.base_channel=4", "trainer.max_epochs=3", "trainer.max_time=null", "checkpoint_every_n_steps=3",
           "logger=csv", "callbacks=minimal", "trainer.enable_model_summary=false", f"hydra.run.dir={run_dir}"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(HELPERS), os.environ.get("PYTHONPATH", "")]))}
    proc = subprocess.Popen([*cmd, "+callbacks.slow._target_=faults.SlowSteps", "+callbacks.slow.seconds=0.3"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    epoch_ckpt = run_dir / "checkpoints" / "epoch000.ckpt"
    deadline = time.monotonic() + 180
    while not epoch_ckpt.exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.1)
    assert epoch_ckpt.exists(), "the run never finished its first epoch"
    time.sleep(1.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    newest = newest_checkpoint(run_dir)
    killed_at = torch.load(newest, map_location="cpu", weights_only=False)["global_step"]
    assert newest.name == "last.ckpt" and 8 < killed_at < 24  # a step save of the second epoch, past epoch000
    done = subprocess.run([*cmd, f"resume={run_dir}", "trainer.log_every_n_steps=1"], capture_output=True, text=True,
                          timeout=300, env=env)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    resumed = sorted((run_dir / "csv").glob("resume_*/metrics.csv"))
    assert len(resumed) == 1 and _logged_steps(resumed[0])[0] in (killed_at - 1, killed_at)
    assert torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)["global_step"] == 24
