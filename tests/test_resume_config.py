"""The parts of ``resume=``: the run's own command line, the comparison with its config.yaml, the resumes record."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from romnistereo.apps.train import resume_argument
from romnistereo.training.lineage import RunFolderError
from romnistereo.training.resume import check_resume_config, config_differences, record_resume, resume_arguments


def _run_folder(tmp_path: Path, overrides: list[str], config_name: str = "train",
                config_dir: str | None = None) -> Path:
    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    sources = [{"path": "romnistereo.conf", "schema": "pkg", "provider": "main"}]
    if config_dir is not None:
        sources.append({"path": config_dir, "schema": "file", "provider": "command-line"})
    (run / ".hydra" / "hydra.yaml").write_text(yaml.safe_dump(
        {"hydra": {"job": {"config_name": config_name}, "runtime": {"config_sources": sources}}}))
    (run / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    return run


def test_resume_composes_the_runs_own_command_line(tmp_path: Path) -> None:
    run = _run_folder(tmp_path, ["variant=zero_context", "seed=2", "profile=synthetic", "trainer.max_steps=90"],
                      config_name="ablation", config_dir="/work/sweeps")
    args = resume_arguments([f"resume={run}", "trainer.max_steps=90", "data.num_workers=0"], run)
    # The sweep job's config name and folder first, its overrides, then the user's (one value per key).
    assert args == ["--config-name", "ablation", "--config-dir", "/work/sweeps", "variant=zero_context", "seed=2",
                    "profile=synthetic", f"resume={run}", "trainer.max_steps=90", "data.num_workers=0"]
    # A config name given by the user stays the user's; a multirun's command line is left alone.
    assert resume_arguments(["-cn", "train", f"resume={run}"], run)[:4] == ["--config-dir", "/work/sweeps", "-cn",
                                                                           "train"]
    assert resume_arguments(["-m", f"resume={run},{run}"], run) == ["-m", f"resume={run},{run}"]


def test_the_resume_argument_is_checked_before_hydra_and_named_for_a_single_run(tmp_path: Path) -> None:
    ckpt = tmp_path / "last.ckpt"
    ckpt.write_bytes(b"")
    gone = tmp_path / "gone"
    assert resume_argument(["seed=1"]) is None
    assert resume_argument([f"resume={ckpt}", "seed=1"]) == str(ckpt)
    assert resume_argument([f"resume={ckpt}", "resume=null"]) is None  # the last value counts
    with pytest.raises(RunFolderError, match=f"{gone}: no such run folder or checkpoint file"):
        resume_argument([f"resume={gone}"])
    # A multirun resumes no single run, but each value is checked; a sweep over values is left to its jobs.
    assert resume_argument(["-m", f"resume={ckpt}"]) is None
    with pytest.raises(RunFolderError, match=str(gone)):
        resume_argument(["--multirun", f"resume={gone}"])
    assert resume_argument(["-m", f"resume={gone},{ckpt}"]) is None


def test_a_run_without_its_hydra_files_cannot_resume(tmp_path: Path) -> None:
    with pytest.raises(RunFolderError, match=r"\.hydra/hydra\.yaml: missing; resume= composes"):
        resume_arguments([f"resume={tmp_path}"], tmp_path)


def test_differences_name_each_key_and_leave_the_record_out() -> None:
    saved = {"model": {"iters": 4, "base_channel": 4}, "module": {"lr": 7e-4}, "code": {"git_commit": "a"},
             "variant": "custom", "resumes": [{"step": 3}]}
    current = {"model": {"iters": 6, "base_channel": 4}, "module": {"lr": 7e-4}, "code": {"git_commit": "b"},
               "variant": "full", "logger": {"csv": {"version": "resume_x"}}}
    assert config_differences(saved, current) == {"logger.csv.version": (None, "resume_x"), "model.iters": (4, 6)}


def test_check_refuses_what_changes_training_and_returns_what_may_change(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    saved = {"model": {"iters": 4}, "module": {"lr": 7e-4}, "data": {"num_workers": 1, "frames": 96},
             "trainer": {"max_time": None, "max_steps": 90}, "resume": None}
    (run / "config.yaml").write_text(yaml.safe_dump(saved))
    allowed = {**saved, "data": {"num_workers": 0, "frames": 96}, "trainer": {"max_time": "00:01:00:00",
                                                                              "max_steps": 90}, "resume": str(run)}
    assert check_resume_config(run, allowed) == {"data.num_workers": (1, 0),
                                                 "trainer.max_time": (None, "00:01:00:00")}
    changed = {**saved, "module": {"lr": 1e-3}, "trainer": {"max_time": None, "max_steps": 200}}
    with pytest.raises(RunFolderError) as err:
        check_resume_config(run, changed)
    message = str(err.value)
    assert message.startswith(f"resume={run} continues the run with its own configuration ({run / 'config.yaml'})")
    assert "module.lr=0.001 (the run has 0.0007); trainer.max_steps=200 (the run has 90)" in message
    assert "init_from=" in message and "\n" not in message
    with pytest.raises(RunFolderError, match=f"the requeued job of {run} continues"):
        check_resume_config(run, changed, "requeue")
    with pytest.raises(RunFolderError, match="config.yaml: missing"):
        check_resume_config(tmp_path, saved)


def test_each_resume_is_appended_to_the_record(tmp_path: Path) -> None:
    (tmp_path / "config.yaml").write_text(yaml.safe_dump({"seed": 3, "model": {"iters": 4}}))
    record_resume(tmp_path, tmp_path / "checkpoints" / "last.ckpt", 50, {}, "resume")
    record_resume(tmp_path, tmp_path / "checkpoints" / "requeue.ckpt", 80, {"data.num_workers": (1, 0)}, "requeue",
                  {"slurm_restart": 1})
    doc = yaml.safe_load((tmp_path / "config.yaml").read_text())
    assert doc["seed"] == 3 and doc["model"] == {"iters": 4}
    assert [(e["how"], e["step"], Path(e["checkpoint"]).name) for e in doc["resumes"]] == [
        ("resume", 50, "last.ckpt"), ("requeue", 80, "requeue.ckpt")]
    assert doc["resumes"][1]["changed"] == {"data.num_workers": {"run": 1, "now": 0}}
    assert doc["resumes"][1]["slurm_restart"] == 1
    assert not list(tmp_path.glob(".*.tmp"))  # written atomically, nothing left beside it
