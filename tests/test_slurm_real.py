"""Runs on a real SLURM through ``hydra/launcher=slurm`` (the ``slurm`` tier: ``bash .ci/slurm_up.sh && python -m
pytest -m slurm``): a sweep to completion, a job whose time limit SLURM signals mid-training (requeued, ending with
the weights of the run never preempted), a cancelled job that resumes with ``resume=``, and a job whose requeue is
refused (it stops untested, without ``metrics.json``).

Timing: SLURM sends ``--signal=USR1@<s>`` up to 30 s (its time-limit check period) before ``s`` seconds ahead of
the limit, so a 2-minute job with ``signal_delay_s=30`` is signalled 60-90 s after its start. Its first attempt
sleeps 1.5 s per step (``faults.SlowFirstAttempt``: 120 s for the 80 steps, so the signal lands mid-training
whatever the start-up takes), the requeued one runs at full speed. Where it lands varies (mid-epoch, an epoch's
last batch, a checkpoint's step); the requeued run ends with the same weights wherever.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from conftest import TINY_EQUI, TINY_N, write_tiny_dataset

pytestmark = [
    pytest.mark.slurm,
    pytest.mark.skipif(shutil.which("sinfo") is None,
                       reason="no SLURM here (sinfo is not on PATH): start one with bash .ci/slurm_up.sh"),
]

HELPERS = Path(__file__).resolve().parent / "helpers"
STEPS = 80


def _exe() -> str:
    exe = shutil.which("romni-train") or str(Path(sys.executable).parent / "romni-train")
    if not Path(exe).exists():
        pytest.fail("the romni-train console script is not installed (pip install -e '.[slurm]')")
    return exe


@pytest.fixture(scope="module")
def tier(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """The tier's tiny dataset, environment (run and cache folders, wandb offline, the fault helpers) and the
    training overrides every job of this module shares."""
    base = tmp_path_factory.mktemp("slurm")
    root = write_tiny_dataset(base / "data" / "tiny", frames=12, test=2).parent  # 8 train + 2 val + 2 test
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLURM_")}
    env.update({"ROMNI_RUNS_DIR": str(base / "runs"), "ROMNI_CACHE_DIR": str(base / "cache"), "WANDB_MODE": "offline",
                "PYTHONPATH": os.pathsep.join(filter(None, [str(HELPERS), env.get("PYTHONPATH", "")]))})
    train = ["data=omnithings", f"paths.data_root={root}", "data.train_sets=[tiny]", "data.test_sets=[tiny]",
             f"data.equirect_size=[{TINY_EQUI[0]},{TINY_EQUI[1]}]", f"data.num_invdepth={TINY_N}",
             "data.num_workers=0", "data.augment=false", "data.val_fraction=0.2", "model.iters=2",
             "model.base_channel=4", f"trainer.max_steps={STEPS}", "trainer.max_time=null",
             "checkpoint_every_n_steps=10", "callbacks=minimal", "trainer.enable_model_summary=false"]
    return {"base": base, "env": env, "train": train}


def _launch(tier: dict[str, object], sweep_dir: Path, *extra: str) -> list[str]:
    return [_exe(), "-m", "hydra/launcher=slurm", "hydra.launcher.gpus_per_node=null", "hydra.launcher.cpus_per_task=1",
            "hydra.launcher.mem_gb=2", "hydra.launcher.partition=debug", f"hydra.sweep.dir={sweep_dir}",
            *tier["train"], *extra]  # type: ignore[misc]


def _job_logs(sweep_dir: Path) -> str:
    return "\n".join(p.read_text(errors="replace") for p in sorted((sweep_dir / ".submitit").glob("*/*_log.*")))


@pytest.fixture(scope="module")
def sweep(tier: dict[str, object]) -> tuple[subprocess.CompletedProcess[str], Path]:
    """A two-job sweep (seed=0,1) to completion; its seed=0 job is also the never-preempted reference."""
    sweep_dir = Path(str(tier["base"])) / "sweep"
    proc = subprocess.run(_launch(tier, sweep_dir, "logger=csv", "seed=0,1", "hydra.launcher.timeout_min=10"),
                          capture_output=True, text=True, timeout=420, env=tier["env"])  # type: ignore[arg-type]
    return proc, sweep_dir


def _weights(run_dir: Path) -> tuple[int, dict[str, torch.Tensor]]:
    ckpt = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    return ckpt["global_step"], ckpt["state_dict"]


def test_sweep_through_slurm_completes(sweep: tuple[subprocess.CompletedProcess[str], Path]) -> None:
    proc, sweep_dir = sweep
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:] + _job_logs(sweep_dir)[-3000:]
    runs = sorted(p.parent.name for p in sweep_dir.glob("*/metrics.json"))
    assert runs == ["0", "1"]
    for run in runs:
        assert _weights(sweep_dir / run)[0] == STEPS
    assert "Traceback" not in proc.stdout + proc.stderr


def test_time_limit_requeues_and_ends_with_the_unpreempted_weights(
        tier: dict[str, object], sweep: tuple[subprocess.CompletedProcess[str], Path]) -> None:
    reference_proc, reference_dir = sweep
    assert reference_proc.returncode == 0, "the reference sweep failed (test_sweep_through_slurm_completes)"
    sweep_dir = Path(str(tier["base"])) / "preempted"
    # The default logger (wandb, offline): SLURM's SIGTERM of the requeue stops its service process.
    proc = subprocess.run(_launch(tier, sweep_dir, "seed=0", "hydra.launcher.timeout_min=2",
                                  "hydra.launcher.signal_delay_s=30", "+callbacks.slow.seconds=1.5",
                                  "+callbacks.slow._target_=faults.SlowFirstAttempt"),
                          capture_output=True, text=True, timeout=480, env=tier["env"])  # type: ignore[arg-type]
    output = proc.stdout + proc.stderr
    logs = _job_logs(sweep_dir)
    assert proc.returncode == 0, output[-3000:] + logs[-3000:]
    assert "Traceback" not in output
    notes = [line for line in output.splitlines() if "was requeued" in line]
    assert notes and all(line.startswith("romni-train: job ") for line in notes), output[-3000:]
    # SLURM's own signal (nothing here sends one), answered by a save and a requeue in the job.
    assert "received SIGUSR1: the run stops after this step, saves checkpoints/requeue.ckpt" in logs
    assert [p.parent.name for p in sweep_dir.glob("*/metrics.json")] == ["0"]
    run_dir = sweep_dir / "0"
    assert (run_dir / "checkpoints" / "requeue.ckpt").is_file()
    step, weights = _weights(run_dir)
    ref_step, reference = _weights(reference_dir / "0")
    assert step == ref_step == STEPS
    assert weights.keys() == reference.keys()
    diff = {k: (weights[k].double() - reference[k].double()).abs().max().item() for k in reference
            if weights[k].is_floating_point() and not torch.equal(weights[k], reference[k])}
    assert not diff, (f"weights differ from the never-preempted run: max |diff| {max(diff.values()):.3g} in "
                      f"{len(diff)} tensors")


def test_scancel_names_the_job_and_the_folder_resumes(tier: dict[str, object]) -> None:
    sweep_dir = Path(str(tier["base"])) / "cancelled"
    run_dir = sweep_dir / "0"
    proc = subprocess.Popen(_launch(tier, sweep_dir, "logger=csv", "seed=2", "hydra.launcher.timeout_min=10",
                                    "+callbacks.slow._target_=faults.SlowSteps", "+callbacks.slow.seconds=0.3"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=tier["env"])  # type: ignore[arg-type]
    last = run_dir / "checkpoints" / "last.ckpt"
    deadline = time.monotonic() + 240
    while not last.exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.5)
    if not last.exists():
        proc.kill()
        out, err = proc.communicate()
        pytest.fail("the job never wrote last.ckpt: " + out[-2000:] + err[-2000:] + _job_logs(sweep_dir)[-2000:])
    (job_id,) = [p.name for p in (sweep_dir / ".submitit").iterdir() if p.is_dir()]
    subprocess.run(["scancel", job_id], check=True, timeout=60)
    out, err = proc.communicate(timeout=240)
    assert proc.returncode == 1, out[-3000:] + err[-3000:]
    lines = [line for line in (out + err).splitlines() if "was cancelled" in line]
    assert lines == [f"romni-train: job {job_id} (#0) was cancelled; its run folder {run_dir} keeps its checkpoints: "
                     f"continue it with romni-train resume={run_dir}"], out[-3000:] + err[-3000:]
    assert "Traceback" not in out + err
    assert not (run_dir / "metrics.json").exists()
    cancelled_at = _weights(run_dir)[0]
    assert 0 < cancelled_at < STEPS

    done = subprocess.run([_exe(), f"resume={run_dir}"], capture_output=True, text=True, timeout=240,
                          env=tier["env"])  # type: ignore[arg-type]
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert (run_dir / "metrics.json").is_file()
    assert _weights(run_dir)[0] == STEPS


def test_a_job_that_cannot_requeue_stops_untested(tier: dict[str, object], tmp_path: Path) -> None:
    sweep_dir = Path(str(tier["base"])) / "unrequeued"
    stub = tmp_path / "bin"  # the job inherits the submitting environment: its scontrol refuses every command
    stub.mkdir()
    (stub / "scontrol").write_text("#!/bin/sh\necho 'scontrol: error: Requeue of job is disabled' >&2\nexit 1\n")
    (stub / "scontrol").chmod(0o755)
    env = {**tier["env"], "PATH": f"{stub}{os.pathsep}{os.environ['PATH']}"}  # type: ignore[dict-item]
    proc = subprocess.run(_launch(tier, sweep_dir, "logger=csv", "seed=3", "hydra.launcher.timeout_min=2",
                                  "hydra.launcher.signal_delay_s=30", "+callbacks.slow.seconds=1.5",
                                  "+callbacks.slow._target_=faults.SlowSteps"),
                          capture_output=True, text=True, timeout=300, env=env)
    output = proc.stdout + proc.stderr
    assert proc.returncode == 1, output[-3000:] + _job_logs(sweep_dir)[-3000:]
    assert "Traceback" not in output
    run_dir = sweep_dir / "0"
    step = _weights(run_dir)[0] if (run_dir / "checkpoints" / "last.ckpt").exists() else 0
    saved = torch.load(run_dir / "checkpoints" / "requeue.ckpt", map_location="cpu",
                       weights_only=False)["global_step"]
    (job_id,) = [p.name for p in (sweep_dir / ".submitit").iterdir() if p.is_dir()]
    (line,) = [line for line in output.splitlines() if line.startswith("romni-train: job ")]
    assert line.startswith(f"romni-train: job {job_id} (#0) ended FAILED without a result: romni-train: error: "
                           f"scontrol requeue {job_id} failed (exit status 1): ")
    assert (f"the run stopped at step {saved} after saving checkpoints/requeue.ckpt, "
            f"untested; continue it with romni-train resume={run_dir}") in line
    assert step <= saved < STEPS
    assert not (run_dir / "metrics.json").exists()


def test_a_study_resumes_its_failed_cell_through_slurm(tier: dict[str, object]) -> None:
    """sweeps/ablation.yaml through hydra/launcher=slurm with one cell failing: romni-study names it, and its resume
    goes through SLURM again (the launcher of the study's runs) into a new folder, the failed one kept."""
    sweeps = Path(__file__).resolve().parents[1] / "sweeps"
    fixed = [*tier["train"], "trainer=cpu", "precision=fp32", "logger=csv",  # type: ignore[misc]
             "+callbacks.fault._target_=faults.CellFaults",
             "+callbacks.fault.variant=${variant}", "+callbacks.fault.seed=${seed}"]
    launch = [_exe(), "-m", "--config-dir", str(sweeps), "--config-name", "ablation", "hydra/launcher=slurm",
              "hydra.launcher.gpus_per_node=null", "hydra.launcher.cpus_per_task=1", "hydra.launcher.mem_gb=2",
              "hydra.launcher.partition=debug", "hydra.launcher.timeout_min=10", *fixed, "variant=full", "seed=5,6"]
    first = subprocess.run(launch, capture_output=True, text=True, timeout=420,
                           env={**tier["env"], "ROMNI_FAIL_CELL": "full:6:3"})  # type: ignore[dict-item]
    assert first.returncode != 0
    args = [str(sweeps / "ablation.yaml"), *fixed, "variant=full", "seed=5,6"]
    study = [sys.executable, "-m", "romnistereo.study.cli"]
    status = subprocess.run([*study, "status", *args, "--json"], capture_output=True, text=True, timeout=120,
                            env=tier["env"])  # type: ignore[arg-type]
    cells = {c["cell"]["seed"]: c for c in json.loads(status.stdout)["cells"]}
    assert {s: c["state"] for s, c in cells.items()} == {"5": "finished", "6": "failed"}, status.stdout[-3000:]
    assert cells["6"]["detail"] == "RuntimeError: injected failure of full:6 at step 3"
    resumed = subprocess.run([*study, "resume", *args], capture_output=True, text=True, timeout=420,
                             env=tier["env"])  # type: ignore[arg-type]
    assert resumed.returncode == 0, resumed.stdout[-3000:] + resumed.stderr[-3000:]
    assert "hydra/launcher=slurm" in resumed.stdout
    after = {c["cell"]["seed"]: c for c in json.loads(subprocess.run(
        [*study, "status", *args, "--json"], capture_output=True, text=True, timeout=120,
        env=tier["env"]).stdout)["cells"]}  # type: ignore[arg-type]
    assert after["6"]["state"] == "finished" and after["6"]["run_dir"] != cells["6"]["run_dir"]
    assert (Path(after["6"]["run_dir"]).parent / ".submitit").is_dir()  # submitted to SLURM, not run here
    assert (Path(cells["6"]["run_dir"]) / "error.log").is_file()
