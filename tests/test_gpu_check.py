"""benchmarks/gpu_check.sh without a GPU: its argument handling, the commands it would run, and its --cpu mode."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "gpu_check.sh"

pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="gpu_check.sh is a bash script; no bash here")


def _check(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    # The venv's bin first, as after `. .venv/bin/activate`.
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    return subprocess.run(["bash", str(SCRIPT), *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                          env=env)


def test_help_names_every_option() -> None:
    proc = _check("--help")
    assert proc.returncode == 0, proc.stderr
    for option in ("--reference-repo", "--out", "--train-time", "--cpu", "--dry-run"):
        assert option in proc.stdout


def test_dry_run_prints_the_gpu_commands(tmp_path: Path) -> None:
    ref = tmp_path / "RomniStereo"
    (ref / "module").mkdir(parents=True)
    (ref / "module" / "network.py").write_text("")
    proc = _check("--dry-run", "--reference-repo", str(ref), "--out", str(tmp_path / "out"))
    assert proc.returncode == 0, proc.stderr
    lines = dict(line.split(": ", 1) for line in proc.stdout.splitlines() if ": " in line)
    assert "-m cuda tests/test_cuda.py" in lines["tests"]
    bench = lines["bench"].replace("\\,", ",")
    assert "--device cuda" in bench and "--cases infer_C4,infer_C32,train_step_C4" in bench
    assert f"--reference-repo {ref}" in bench and "--size paper" in bench
    assert lines["train"].startswith("romni-train trainer=gpu trainer.max_time=00:00:03:00")
    assert f"hydra.run.dir={tmp_path / 'out' / 'train_run'}" in lines["train"]
    assert not (tmp_path / "out").exists()  # a dry run writes nothing


@pytest.mark.parametrize(("args", "message"), [
    (["--bogus"], "unknown argument '--bogus'"),
    (["--train-time", "3min"], "expected DD:HH:MM:SS"),
    (["--reference-repo", "/nonexistent"], "no module/network.py there"),
    (["--reference-repo"], "--reference-repo needs a path"),
])
def test_bad_arguments_are_one_clear_error(args: list[str], message: str) -> None:
    proc = _check(*args, "--dry-run")
    assert proc.returncode == 2
    assert message in proc.stderr and "Traceback" not in proc.stderr


def test_a_folder_with_results_is_not_overwritten(tmp_path: Path) -> None:
    (tmp_path / "bench_cuda.json").write_text("{}")
    proc = _check("--out", str(tmp_path), "--cpu")
    assert proc.returncode == 2 and "already holds files" in proc.stderr
    assert (tmp_path / "bench_cuda.json").read_text() == "{}"


def test_without_cuda_the_gpu_mode_refuses_and_points_to_cpu(tmp_path: Path) -> None:
    import torch

    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present: the GPU mode would run (benchmarks/gpu_check.sh)")
    proc = _check("--out", str(tmp_path / "out"))
    assert proc.returncode == 2 and "no CUDA device" in proc.stderr and "--cpu" in proc.stderr


@pytest.mark.slow
def test_cpu_mode_runs_every_step(tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc = _check("--cpu", "--out", str(out), "--train-time", "00:00:00:10", timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "===== gpu_check summary (cpu) =====" in proc.stdout
    for step in ("tests", "bench", "train"):
        assert f"{step}: passed" in proc.stdout
    report = json.loads((out / "bench_cpu.json").read_text())
    assert set(report) == {"infer_C4", "infer_C32", "train_step_C4"}
    assert all(e["ours_s"] > 0 and "error" not in e for e in report.values())
    assert (out / "train_run" / "checkpoints" / "last.ckpt").is_file()
    assert "skipped" in (out / "tests.log").read_text()  # no CUDA here: the cuda tests skip, with the reason
