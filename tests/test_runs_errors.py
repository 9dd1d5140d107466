"""``romni-train`` answers bad input in a line naming the key, file or folder, with a non-zero exit and no traceback."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from romnistereo.apps.train import main as train_main
from romnistereo.training.run import TrainConfigError

from conftest import TINY_EQUI, TINY_N


def _main(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    """Run ``romni-train ARGV`` in this process; (exit status, stderr + stdout)."""
    monkeypatch.setattr(sys, "argv", ["romni-train", *argv])
    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    with pytest.raises(SystemExit) as exit_info:
        train_main()
    out = capsys.readouterr()
    return int(exit_info.value.code or 0), out.err + out.out


def _tiny(root: Path) -> list[str]:
    return ["data=omnithings", f"paths.data_root={root}", "data.train_sets=[tiny]", "data.test_sets=[tiny]",
            f"data.equirect_size=[{TINY_EQUI[0]},{TINY_EQUI[1]}]", f"data.num_invdepth={TINY_N}",
            "data.num_workers=0", "model.iters=2", "trainer.max_epochs=1", "logger=csv", "callbacks=minimal"]


def test_resume_without_checkpoint_is_one_line_from_the_console_script(tmp_path: Path) -> None:
    exe = shutil.which("romni-train") or str(Path(sys.executable).parent / "romni-train")
    if not Path(exe).exists():
        pytest.fail("the romni-train console script is not installed (pip install -e .)")
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    proc = subprocess.run([exe, f"resume={tmp_path}"], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr + proc.stdout
    assert proc.stderr.strip().splitlines() == [
        f"romni-train: error: {tmp_path}: no checkpoint found (looked for checkpoints/*.ckpt and hpc_ckpt_*.ckpt); "
        "nothing to resume from. Start a new run without resume=, or pass the run folder of a run that saved a "
        "checkpoint"]


def _run_folders() -> list[Path]:
    return [p for p in (Path(os.environ["ROMNI_RUNS_DIR"]) / "train").glob("*") if p.is_dir()]


@pytest.mark.parametrize(("argv", "expected"), [
    (["init_from=/nonexistent.ckpt"], "/nonexistent.ckpt: no such run folder or checkpoint file"),
    (["trainer.max_steps=abc"], "trainer.max_steps='abc': expected a whole number"),
    (["model.backend=bogus"], "model.backend=bogus: expected one of auto, reference"),
    (["precision=fp16"], "precision=fp16: expected one of fp32, bf16, fp16-mixed"),
    (["checkpoint_every_n_steps=-3"], "checkpoint_every_n_steps=-3"),
    (["module.lr=abc"], "module.lr='abc': expected a number > 0"),
    (["module.nonfinite_loss=foo"], "module.nonfinite_loss='foo': expected raise or skip"),
    (["module.pct_start=1.5"], "module.pct_start=1.5: expected a number between 0 and 1"),
    (["module.train_iters=0"], "module.train_iters=0: expected a whole number >= 1"),
])
def test_bad_keys_are_named_before_a_run_folder_is_made(monkeypatch: pytest.MonkeyPatch,
                                                         capsys: pytest.CaptureFixture[str],
                                                         tiny_dataset: Callable[..., Path], argv: list[str],
                                                         expected: str) -> None:
    status, out = _main(monkeypatch, capsys, *_tiny(tiny_dataset().parent), *argv)
    assert status == 2 and "Traceback" not in out
    assert out.strip().splitlines() == [f"romni-train: error: {out.split('error: ', 1)[1].strip()}"]
    assert f"romni-train: error: {expected}" in out
    assert _run_folders() == []  # refused before anything was built or written


def test_an_objective_the_run_did_not_log_is_named(monkeypatch: pytest.MonkeyPatch,
                                                   capsys: pytest.CaptureFixture[str],
                                                   tiny_dataset: Callable[..., Path]) -> None:
    status, out = _main(monkeypatch, capsys, *_tiny(tiny_dataset().parent), "objective=val/bogus")
    assert status == 2 and "romni-train: error: objective=val/bogus: this run logged no such metric; it logged " in out
    assert "Traceback" not in out


def test_gpu_experiment_without_gpu_says_what_to_override(monkeypatch: pytest.MonkeyPatch,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    status, out = _main(monkeypatch, capsys, "experiment=pretrain")
    assert status == 2 and "Traceback" not in out
    assert "experiment=pretrain chose trainer=gpu" in out and "override trainer=cpu" in out
    status, out = _main(monkeypatch, capsys, "trainer=gpu")
    assert status == 2 and "romni-train: error: trainer=gpu, but this machine has no CUDA GPU" in out


def test_missing_data_root_and_dataset_without_config(monkeypatch: pytest.MonkeyPatch,
                                                      capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    status, out = _main(monkeypatch, capsys, *_tiny(tmp_path / "nowhere"))
    assert status == 2 and "Traceback" not in out
    assert f"{tmp_path / 'nowhere' / 'tiny'}: dataset folder not found" in out
    assert _run_folders() == []  # found before the model, the trainer or config.yaml
    (tmp_path / "data" / "tiny").mkdir(parents=True)  # a folder without config.yaml
    status, out = _main(monkeypatch, capsys, *_tiny(tmp_path / "data"))
    assert status == 2 and "Traceback" not in out
    assert str(tmp_path / "data" / "tiny") in out and "config.yaml" in out


def test_unknown_group_option_is_hydras_short_message(monkeypatch: pytest.MonkeyPatch,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    status, out = _main(monkeypatch, capsys, "model/volume_generator=bogus")
    assert status != 0 and "Traceback" not in out
    assert "model/volume_generator" in out and "bogus" in out and "Available options" in out


def test_full_error_shows_the_traceback(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
                                        tiny_dataset: Callable[..., Path]) -> None:
    monkeypatch.setattr(sys, "argv", ["romni-train", *_tiny(tiny_dataset().parent), "model.backend=bogus"])
    monkeypatch.setenv("HYDRA_FULL_ERROR", "1")
    with pytest.raises(TrainConfigError, match="model.backend=bogus"):
        train_main()


def test_missing_logger_package_names_the_extra(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
                                                tiny_dataset: Callable[..., Path]) -> None:
    import lightning.fabric.loggers.tensorboard as tb

    # This environment may have tensorboard installed; a user's may not.
    monkeypatch.setattr(tb, "_TENSORBOARD_AVAILABLE", False)
    monkeypatch.setattr(tb, "_TENSORBOARDX_AVAILABLE", False)
    argv = [a for a in _tiny(tiny_dataset().parent) if not a.startswith("logger=")]
    status, out = _main(monkeypatch, capsys, *argv, "logger=tensorboard")
    assert status == 2 and "Traceback" not in out
    assert "romni-train: error: logger.tensorboard (lightning.pytorch.loggers.TensorBoardLogger) needs a package " \
           "that is not installed" in out
    assert "pip install -e '.[tensorboard]'" in out
