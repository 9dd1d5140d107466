"""A killed run resumed with ``resume=`` is the run never killed: same frames, augmentation, optimiser, schedule and
random state, so the same final weights to the bit; ``resume=`` alone runs the run's own configuration, refuses a
change of what is trained, and records each resume in the run's ``config.yaml``."""

from __future__ import annotations

import csv
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
import yaml

from conftest import TINY_EQUI, TINY_N

HELPERS = Path(__file__).resolve().parent / "helpers"
STEPS = 16  # 8 training frames a epoch (10 train frames, 2 held out), 2 epochs


def _exe() -> str:
    exe = shutil.which("romni-train") or str(Path(sys.executable).parent / "romni-train")
    if not Path(exe).exists():
        pytest.fail("the romni-train console script is not installed (pip install -e .)")
    return exe


def _command(root: Path, run_dir: Path, *extra: str) -> list[str]:
    # Augmented, with a loader worker and a learning rate that is not the default: what a resume must keep.
    return [_exe(), "data=omnithings", f"paths.data_root={root}", "data.train_sets=[tiny]", "data.test_sets=[tiny]",
            f"data.equirect_size=[{TINY_EQUI[0]},{TINY_EQUI[1]}]", f"data.num_invdepth={TINY_N}",
            "data.num_workers=1", "data.augment=true", "data.val_fraction=0.2", "data.max_val_frames=2",
            "model.iters=2", "module.lr=2e-3", "seed=5", "trainer.max_epochs=2", "trainer.max_time=null",
            "trainer.log_every_n_steps=1", "checkpoint_every_n_steps=3", "test=false", "logger=csv",
            "callbacks=minimal", "trainer.enable_model_summary=false", f"hydra.run.dir={run_dir}", *extra]


def _run(cmd: list[str], env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)


def _final(run_dir: Path) -> dict:
    return torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)


def _losses(run_dir: Path) -> dict[int, str]:
    """train/loss by step over every part of the run's CSV log (the first part and each resume's sub-folder)."""
    out: dict[int, str] = {}
    for path in sorted((run_dir / "csv").glob("**/metrics.csv")):
        with path.open() as f:
            out.update({int(r["step"]): r["train/loss"] for r in csv.DictReader(f) if r.get("train/loss")})
    return out


def _assert_same_training(a: dict, b: dict) -> None:
    assert a["global_step"] == b["global_step"] == STEPS
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), f"{key} differs by {(value - b['state_dict'][key]).abs().max()}"
    for (i, sa), (j, sb) in zip(a["optimizer_states"][0]["state"].items(), b["optimizer_states"][0]["state"].items()):
        assert i == j and all(torch.equal(sa[k], sb[k]) for k in sa), f"optimiser state of parameter {i} differs"
    assert a["lr_schedulers"] == b["lr_schedulers"]


@pytest.mark.slow  # three whole runs, two of them killed (the slow tier: -m slow)
def test_killed_runs_resume_to_the_uninterrupted_weights(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    root = tiny_dataset(frames=12, test=2).parent
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(HELPERS), os.environ.get("PYTHONPATH")]))}
    env.pop("HYDRA_FULL_ERROR", None)

    whole = tmp_path / "whole"
    done = _run(_command(root, whole), env)
    assert done.returncode == 0, done.stderr[-3000:]

    # Killed mid-epoch (step 5 of 8; newest save: step 3), and killed just after the epoch-end save (step 8).
    for name, kill_at, saved_at in (("mid_epoch", 5, 3), ("epoch_end", 8, 8)):
        run_dir = tmp_path / name
        kill = ["+callbacks.kill._target_=faults.KillOnce", f"+callbacks.kill.step={kill_at}",
                f"+callbacks.kill.marker={tmp_path / (name + '.killed')}"]
        killed = _run(_command(root, run_dir, *kill), env)
        assert killed.returncode == -9, killed.stderr[-3000:]  # a real SIGKILL of the training process
        config_before = (run_dir / "config.yaml").read_bytes()

        if name == "mid_epoch":  # a change of what is trained is refused in one line naming it; nothing touched
            refused = _run([_exe(), f"resume={run_dir}", "module.lr=1e-3", "model.iters=3"], env)
            assert refused.returncode == 2 and "Traceback" not in refused.stderr
            lines = refused.stderr.strip().splitlines()
            assert len(lines) == 1 and "module.lr=0.001 (the run has 0.002)" in lines[0]
            assert "model.iters=3 (the run has 2)" in lines[0]
            assert (run_dir / "config.yaml").read_bytes() == config_before

        # resume= alone: the run's own configuration (its learning rate, data, steps, callbacks). The loader
        # workers may change: the draws are seeded per frame, not per worker.
        extra = ["data.num_workers=0"] if name == "epoch_end" else []
        resumed = _run([_exe(), f"resume={run_dir}", *extra], env)
        assert resumed.returncode == 0, resumed.stderr[-3000:]
        assert f"run folder: {run_dir}" in resumed.stdout

        _assert_same_training(_final(whole), _final(run_dir))
        assert _losses(run_dir) == _losses(whole)  # every step logged, with the uninterrupted run's loss
        record = yaml.safe_load((run_dir / "config.yaml").read_text())
        assert record["module"]["lr"] == 2e-3 and record["model"]["iters"] == 2
        [entry] = record["resumes"]
        assert entry["how"] == "resume" and entry["step"] == saved_at
        assert Path(entry["checkpoint"]).parent == run_dir / "checkpoints"
        changed = set(entry["changed"])
        assert ("data.num_workers" in changed) == (name == "epoch_end")
        assert changed <= {"data.num_workers", "logger.csv.version"}


def _slurm_env(env: dict[str, str], tmp_path: Path, restarts: int) -> dict[str, str]:
    """A one-process SLURM batch task with a stub ``scontrol`` that records the requeue (SLURM would then restart
    the job: the test runs the same command again with ``SLURM_RESTART_COUNT``)."""
    stub = tmp_path / "bin"
    stub.mkdir(exist_ok=True)
    (stub / "scontrol").write_text(f'#!/bin/sh\necho "$@" >> {tmp_path / "requeued.txt"}\n')
    (stub / "scontrol").chmod(0o755)
    out = {k: v for k, v in env.items() if not k.startswith("SLURM_")}
    out.update({"SLURM_JOB_ID": "4343", "SLURM_JOB_NAME": "romni-train", "SLURM_NTASKS": "1",
                "SLURM_NTASKS_PER_NODE": "1", "SLURM_PROCID": "0", "SLURM_LOCALID": "0", "SLURM_NODEID": "0",
                "SLURM_NODELIST": "localhost", "PATH": f"{stub}{os.pathsep}{env['PATH']}"})
    if restarts:
        out["SLURM_RESTART_COUNT"] = str(restarts)
    return out


# A run bounded by trainer.max_steps is one Lightning always restarts (iteration-based training): saved after an
# epoch's last batch, it must go on with the next epoch, not with one more batch of the finished one.
@pytest.mark.parametrize(("signal_at", "where", "bound"), [
    (5, "mid-epoch", []), (7, "on an epoch's last batch", []),
    (7, "on an epoch's last batch of a run bounded by its steps", [f"trainer.max_steps={STEPS}"]),
])
def test_a_requeued_run_ends_with_the_unpreempted_weights(tiny_dataset: Callable[..., Path], tmp_path: Path,
                                                           signal_at: int, where: str, bound: list[str]) -> None:
    root = tiny_dataset(frames=12, test=2).parent
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(HELPERS), os.environ.get("PYTHONPATH")]))}
    env.pop("HYDRA_FULL_ERROR", None)
    whole = tmp_path / "whole"
    assert _run(_command(root, whole, *bound), env).returncode == 0

    run_dir = tmp_path / "requeued"
    signal = ["+callbacks.signal._target_=faults.SignalOnce", f"+callbacks.signal.step={signal_at}",
              f"+callbacks.signal.marker={tmp_path / 'signalled'}"]
    first = _run(_command(root, run_dir, *bound, *signal), _slurm_env(env, tmp_path, 0))
    assert first.returncode == 0, first.stderr[-3000:]  # requeued: the job ends without a result
    assert (tmp_path / "requeued.txt").read_text().split() == ["requeue", "4343"]
    saved = torch.load(run_dir / "checkpoints" / "requeue.ckpt", map_location="cpu", weights_only=True)
    assert saved["global_step"] == signal_at + 1  # the signalled step finished, then the save
    assert not (run_dir / "metrics.json").exists()

    again = _run(_command(root, run_dir, *bound, *signal), _slurm_env(env, tmp_path, 1))  # the requeued job
    assert again.returncode == 0, again.stderr[-3000:]
    _assert_same_training(_final(whole), _final(run_dir))
    assert _losses(run_dir) == _losses(whole), where  # each step logged, the signalled one before the save
    [entry] = yaml.safe_load((run_dir / "config.yaml").read_text())["resumes"]
    assert entry["how"] == "requeue" and entry["step"] == signal_at + 1 and entry["slurm_restart"] == 1
