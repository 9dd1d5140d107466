"""The cluster launchers: ``hydra/launcher=slurm`` sizes the SLURM job from the trainer, and a submitit sweep runs
end to end on this CPU (``hydra/launcher=submitit_local``, the same launcher code as SLURM without the queue)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml

from tests.conftest import TINY_EQUI, TINY_N

try:
    import hydra_plugins.hydra_submitit_launcher  # noqa: F401

    HAVE_SUBMITIT = True
except ImportError:
    HAVE_SUBMITIT = False

needs_submitit = pytest.mark.skipif(
    not HAVE_SUBMITIT, reason="hydra-submitit-launcher is not installed: pip install -e '.[slurm]'"
)


def _romni_train(*args: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    # The console script's own module, so the test runs the interpreter under test.
    code = "import sys; from romnistereo.apps.entry import train; sys.argv[0] = 'romni-train'; train()"
    return subprocess.run([sys.executable, "-c", code, *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "HYDRA_FULL_ERROR": "1"})


def _resolved(tmp_path: Path, *overrides: str) -> dict[str, Any]:
    proc = _romni_train("hydra/launcher=slurm", *overrides, "--cfg", "all", "--resolve", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = yaml.safe_load(proc.stdout)
    assert isinstance(doc, dict)
    return doc


def _sbatch_script(launcher: dict[str, Any], folder: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    """The sbatch script submitit writes for these launcher keys, mapped as Hydra's SlurmLauncher maps them."""
    import submitit
    from hydra_plugins.hydra_submitit_launcher.config import BaseQueueConf
    from omegaconf import OmegaConf

    # submitit's SLURM executor looks for srun on PATH; nothing is submitted here.
    bin_dir = folder / "bin"
    bin_dir.mkdir(parents=True)
    (bin_dir / "srun").write_text("#!/bin/sh\nexit 1\n")
    (bin_dir / "srun").chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    executor = submitit.AutoExecutor(folder=str(folder / "submitit"), cluster="slurm",
                                     slurm_max_num_timeout=launcher["max_num_timeout"])
    base = set(OmegaConf.structured(BaseQueueConf).keys())
    executor.update_parameters(**{k if k in base else f"slurm_{k}": v for k, v in launcher.items()
                                  if k not in ("_target_", "submitit_folder", "max_num_timeout")})
    return executor._executor._make_submission_file_text("python -m job", "uid")


@needs_submitit
def test_slurm_launcher_sizes_the_job_from_the_trainer(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    doc = _resolved(tmp_path, "trainer=ddp", "trainer.devices=4", "hydra.launcher.partition=gpu")
    launcher = doc["hydra"]["launcher"]
    assert launcher["tasks_per_node"] == 4
    assert launcher["gpus_per_node"] == 4
    assert launcher["nodes"] == 1
    assert launcher["_target_"].endswith("SlurmLauncher")

    script = _sbatch_script(launcher, tmp_path, monkeypatch)
    assert "#SBATCH --ntasks-per-node=4" in script
    assert "#SBATCH --gpus-per-node=4" in script
    assert "#SBATCH --partition=gpu" in script
    # Lightning's SLURMEnvironment requeues on SIGUSR1: SLURM must send that one (and only that one) in time.
    signals = [line for line in script.splitlines() if line.startswith("#SBATCH --signal=")]
    assert signals == [f"#SBATCH --signal=USR1@{launcher['signal_delay_s']}"]
    assert "#SBATCH --requeue" in script
    assert f"#SBATCH --time={launcher['timeout_min']}" in script


@needs_submitit
@pytest.mark.parametrize("devices", ["-1", "auto"])
def test_slurm_launcher_refuses_devices_it_cannot_size(tmp_path: Path, devices: str) -> None:
    proc = _romni_train("-m", "hydra/launcher=slurm", "trainer=ddp", f"trainer.devices={devices}",
                        f"paths.runs_dir={tmp_path / 'runs'}", cwd=tmp_path)
    proc_short = subprocess.run(proc.args, cwd=tmp_path, capture_output=True, text=True, timeout=300,
                                env={k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"})
    assert proc.returncode != 0 and proc_short.returncode != 0
    assert "Traceback" not in proc_short.stderr
    assert (f"hydra/launcher=slurm needs trainer.devices as a GPU count per node (one SLURM task each), got "
            f"{int(devices) if devices != 'auto' else repr(devices)}") in proc_short.stderr
    assert "set trainer.devices=<GPUs per node>" in proc_short.stderr
    assert not (tmp_path / "runs").exists()  # nothing was submitted


@needs_submitit
def test_slurm_launcher_keys_are_overridable(tmp_path: Path) -> None:
    doc = _resolved(tmp_path, "trainer=ddp", "trainer.devices=2", "trainer.num_nodes=3",
                    "hydra.launcher.cpus_per_task=4", "hydra.launcher.mem_gb=32", "hydra.launcher.timeout_min=90",
                    "hydra.launcher.signal_delay_s=600", "hydra.launcher.gpus_per_node=8")
    launcher = doc["hydra"]["launcher"]
    assert (launcher["tasks_per_node"], launcher["nodes"], launcher["gpus_per_node"]) == (2, 3, 8)
    assert (launcher["cpus_per_task"], launcher["mem_gb"], launcher["timeout_min"]) == (4, 32, 90)
    assert launcher["additional_parameters"]["signal"] == "USR1@600"


@needs_submitit
def test_submitit_local_sweep_runs_both_jobs(tmp_path: Path, tiny_dataset: Callable[..., Path]) -> None:
    root = tiny_dataset().parent
    runs = tmp_path / "runs"
    tiny = [
        "data=omnithings", f"paths.data_root={root}", "data.train_sets=[tiny]", "data.test_sets=[tiny]",
        f"data.equirect_size=[{TINY_EQUI[0]},{TINY_EQUI[1]}]", f"data.num_invdepth={TINY_N}", "data.num_workers=0",
        "data.augment=false", "model.iters=2", "logger=csv", "trainer.enable_model_summary=false",
    ]
    start = time.monotonic()
    proc = _romni_train("-m", "hydra/launcher=submitit_local", "seed=0,1", "trainer.max_steps=3",
                        "trainer.max_time=null", "test=false", *tiny, cwd=tmp_path, timeout=600)
    elapsed = time.monotonic() - start
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    sweeps = list((runs / "train" / "multirun").iterdir())
    assert len(sweeps) == 1, sweeps
    for job in ("0", "1"):
        run = sweeps[0] / job
        assert (run / "checkpoints" / "last.ckpt").is_file(), sorted(p.name for p in run.iterdir())
        assert yaml.safe_load((run / ".hydra" / "overrides.yaml").read_text())[0] == f"seed={job}"
    print(f"submitit_local sweep of two jobs: {elapsed:.1f} s")
