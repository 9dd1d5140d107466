"""romni-study on run folders written by hand: each cell's state, the resume plan, extensions, the plan sweeper,
the run lock and error record; and (slow) a whole sweep with one job failed and one killed, resumed and extended."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from contextlib import AbstractContextManager
from pathlib import Path

import pytest
import torch
import yaml
from hydra.errors import HydraException

from romnistereo.apps.study_sweeper import StudySweeper, read_plan
from romnistereo.locks import hold_lock, lock_holder
from romnistereo.study import cli
from romnistereo.study.launch import extension_cells, resume_plan
from romnistereo.study.spec import StudyError, study_from_config
from romnistereo.study.status import (
    FAILED,
    FINISHED,
    KILLED,
    MISSING,
    PENDING,
    RUNNING,
    status_table,
    study_status,
)
from romnistereo.training.liveness import RunLockedError, last_error, record_failure, run_activity, run_lock

from conftest import TINY_EQUI, TINY_N, VARIANT_MODELS

REPO = Path(__file__).resolve().parents[1]
SWEEPS = REPO / "sweeps"
FIXED = ["profile=synthetic"]


def write_job(folder: Path, variant: str, seed: int, fixed: list[str] = FIXED, state: str = FINISHED,
              omnithings: float = 5.0, constant: float = 18.0, step: int = 40, requeues: int = 0) -> Path:
    """A run folder of sweeps/ablation.yaml as a multirun job leaves it (``.hydra/`` files, config, results)."""
    folder.mkdir(parents=True)
    (folder / ".hydra").mkdir()
    sources = [{"path": "romnistereo.conf", "schema": "pkg", "provider": "main"},
               {"path": str(SWEEPS), "schema": "file", "provider": "command-line"}]
    (folder / ".hydra" / "hydra.yaml").write_text(yaml.safe_dump({"hydra": {
        "job": {"config_name": "ablation"}, "runtime": {"config_sources": sources},
        "overrides": {"hydra": ["hydra.mode=MULTIRUN"], "task": [f"variant={variant}", f"seed={seed}", *fixed]}}}))
    (folder / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump([f"variant={variant}", f"seed={seed}", *fixed]))
    (folder / "config.yaml").write_text(yaml.safe_dump({
        "task_name": "ablation", "seed": seed, "variant": variant, "stage": "pretrain",
        "model": {"base_channel": 4, "volume_generator": VARIANT_MODELS[variant][0],
                  "context": {"_target_": f"romnistereo.model.{VARIANT_MODELS[variant][1]}", "_partial_": True}},
        "data": {"test_sets": ["omnithings"]}, "trainer": {"max_epochs": -1},
        "paths": {"runs_dir": str(folder.parents[2])},
        **({"resumes": [{"how": "requeue", "step": 10 * i} for i in range(requeues)]} if requeues else {})}))
    if state in (KILLED, FAILED, FINISHED):
        (folder / "checkpoints").mkdir()
        torch.save({"global_step": step}, folder / "checkpoints" / "last.ckpt")
    if state == FINISHED:
        (folder / "metrics.json").write_text(json.dumps({"omnithings": {"MAE": omnithings}}))
        (folder / "baseline_metrics.json").write_text(json.dumps({"omnithings": {"MAE": constant}}))
    if state == FAILED:
        try:
            raise ValueError("loss is nan at step 12")
        except ValueError as err:
            record_failure(folder, err)
    return folder


@pytest.fixture
def runs(tmp_path: Path) -> Path:
    return Path(os.environ["ROMNI_RUNS_DIR"])


def two_variants(runs: Path) -> tuple[list[str], dict[str, Path]]:
    """sweeps/ablation.yaml with variant=full,interleaving seed=0,1,2: five run folders, one cell without a run."""
    sweep = runs / "ablation" / "multirun" / "2026-01-01_00-00-00"
    folders = {
        "full-0": write_job(sweep / "0", "full", 0),
        "full-1": write_job(sweep / "1", "full", 1, state=FAILED),
        "full-2": write_job(sweep / "2", "full", 2, state=KILLED, step=37, requeues=2),
        "interleaving-0": write_job(sweep / "3", "interleaving", 0, omnithings=19.0),
        "interleaving-1": write_job(sweep / "4", "interleaving", 1, state=RUNNING),
        # another study: the same config with other fixed overrides
        "other": write_job(sweep / "6", "full", 0, fixed=["profile=real"]),
    }
    # what Hydra's sweeper saves beside its jobs: the launch's overrides as typed
    (sweep / "multirun.yaml").write_text(yaml.safe_dump({"hydra": {"overrides": {
        "task": [*FIXED, "variant=full,interleaving", "seed=0,1,2"]}}}))
    return [*FIXED, "variant=full,interleaving", "seed=0,1,2"], folders


def test_status_names_each_cells_state_and_why(runs: Path) -> None:
    overrides, folders = two_variants(runs)
    with run_lock(folders["interleaving-1"]):
        status = study_status(study_from_config(SWEEPS, "ablation", overrides))
    states = {(c.values["variant"], c.values["seed"]): c for c in status.cells}
    assert {k: c.state for k, c in states.items()} == {
        ("full", "0"): FINISHED, ("full", "1"): FAILED, ("full", "2"): KILLED, ("interleaving", "0"): FINISHED,
        ("interleaving", "1"): RUNNING, ("interleaving", "2"): MISSING}
    assert states["full", "1"].run.detail == "ValueError: loss is nan at step 12"
    assert states["full", "1"].run.log == folders["full-1"] / "error.log"
    assert states["full", "2"].run.step == 37 and states["full", "2"].resumable
    assert states["full", "2"].run.detail == "stopped without an error; newest checkpoint last.ckpt at step 37 " \
        "(preempted: SLURM requeued it 2 times before)"
    # 19.0 against the constant predictor's 18.0: flagged
    assert states["interleaving", "0"].not_better == ["omnithings"] and states["full", "0"].not_better == []
    assert status.totals == {FINISHED: 2, RUNNING: 1, PENDING: 0, FAILED: 1, KILLED: 1, MISSING: 1}
    assert not status.complete
    assert status.others == [folders["other"].resolve()]


def test_status_command_table_json_and_exit_status(runs: Path, capsys: pytest.CaptureFixture[str]) -> None:
    overrides, folders = two_variants(runs)
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["status", str(SWEEPS / "ablation.yaml"), *overrides, "--json"])
    assert exit_info.value.code == 1
    doc = json.loads(capsys.readouterr().out)
    # no process holds interleaving-1's lock here: killed before its first checkpoint
    assert doc["complete"] is False and doc["totals"]["killed"] == 2
    killed = next(c for c in doc["cells"] if c["cell"] == {"variant": "full", "seed": "2"})
    assert killed["state"] == "killed" and killed["checkpoint_step"] == 37
    assert killed["run_dir"] == str(folders["full-2"].resolve())
    # the runs folder alone finds the same study (the launch's overrides are in the jobs' .hydra files)
    with pytest.raises(SystemExit):
        cli.main(["status", str(runs / "ablation" / "multirun")])
    table = capsys.readouterr().out
    assert "FAILED" in table and "ValueError: loss is nan at step 12" in table and "MISSING" in table
    # interleaving's one finished seed (19.0 against 18.0) makes its row's mean not better either
    assert "NOT BETTER THAN THE CONSTANT PREDICTOR:\n  ablation row interleaving (mean of 1 run): omnithings MAE " \
        "19.00 is not better than the constant predictor's 18.00" in table
    # a study whose cells all finished exits 0 (profile=real: the one run of that study)
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["status", str(SWEEPS / "ablation.yaml"), "profile=real", "variant=full", "seed=0"])
    assert exit_info.value.code == 0


def test_status_refuses_a_missing_sweep_file_by_name(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["status", str(tmp_path / "nope.yaml")])
    assert exit_info.value.code == 2
    assert f"{tmp_path / 'nope.yaml'}: no such sweep config file or runs folder" in capsys.readouterr().err


def test_resume_plan_continues_killed_runs_and_restarts_failed_and_missing(runs: Path) -> None:
    overrides, folders = two_variants(runs)
    with run_lock(folders["interleaving-1"]):
        plan = resume_plan(study_status(study_from_config(SWEEPS, "ablation", overrides)))
    assert plan.jobs == [["variant=full", "seed=1"], ["variant=full", "seed=2", f"resume={folders['full-2'].resolve()}"],
                         ["variant=interleaving", "seed=2"]]
    assert [(dict(c), kept) for c, _, kept in plan.started] == [
        ({"variant": "full", "seed": "1"}, folders["full-1"].resolve()), ({"variant": "interleaving", "seed": "2"}, None)]


def _live_launch(sweep_dir: Path, overrides: list[str], plan: Path | None = None
                 ) -> AbstractContextManager[None]:
    """The lock a multirun's process holds while its jobs run (apps/launch_lock.py), as that process writes it."""
    info = {"config_dir": str(SWEEPS), "config_name": "ablation", "overrides": overrides,
            "params": {"variant": "interleaving,all_weighting,no_grid_embedding,zero_context,full", "seed": "0,1,2"},
            "plan": str(plan) if plan else None}
    return hold_lock(sweep_dir / "launch.lock", info, "busy")


def test_a_live_launchs_jobs_not_started_yet_are_pending_and_not_resumed(runs: Path,
                                                                         capsys: pytest.CaptureFixture[str]) -> None:
    overrides, folders = two_variants(runs)
    # a second launch, still running: seed 3 of full has started, seed 4 waits for a free CPU
    live = runs / "ablation" / "multirun" / "2026-01-02_00-00-00"
    with _live_launch(live, [*FIXED, "variant=full", "seed=3,4"]):
        started = write_job(live / "0", "full", 3, state=RUNNING)
        with run_lock(started):
            status = study_status(study_from_config(SWEEPS, "ablation", overrides))
            states = {(c.values["variant"], c.values["seed"]): c for c in status.cells}
            assert states["full", "3"].state == RUNNING and states["full", "4"].state == PENDING
            assert states["full", "4"].pending.startswith(f"waiting in the live launch {live.resolve()} (pid ")
            # the first launch's cells are not the live launch's: they keep their states
            assert states["full", "1"].state == FAILED and states["interleaving", "2"].state == MISSING
            assert not status.complete and status.totals[PENDING] == 1
            plan = resume_plan(status)
            assert ["variant=full", "seed=4"] not in plan.jobs and ["variant=interleaving", "seed=2"] in plan.jobs
            with pytest.raises(SystemExit) as exit_info:
                cli.main(["status", str(SWEEPS / "ablation.yaml"), *overrides])
            assert exit_info.value.code == 1
            table = capsys.readouterr().out
            assert "PENDING" in table and "1 pending" in table
    # the launch ended (killed) without starting seed 4: no process holds the lock; the cell it never started is
    # still one of the study's (the lock file keeps what the launch set out to run), missing, and resume starts it
    assert lock_holder(live / "launch.lock") is None
    after = study_status(study_from_config(SWEEPS, "ablation", overrides))
    assert {(c.values["variant"], c.values["seed"]): c.state for c in after.cells}["full", "4"] == MISSING
    assert ["variant=full", "seed=4"] in resume_plan(after).jobs


def test_a_live_resume_leaves_the_cells_of_its_plan_pending(runs: Path) -> None:
    overrides, folders = two_variants(runs)
    plan = runs / "plan.yaml"
    plan.write_text(yaml.safe_dump({"jobs": [["variant=full", "seed=1"],
                                             ["variant=full", "seed=2", f"resume={folders['full-2']}"]]}))
    live = runs / "ablation" / "multirun" / "2026-01-02_00-00-00"
    with _live_launch(live, [*FIXED, "hydra/sweeper=study", f"hydra.sweeper.plan={plan}"], plan):
        status = study_status(study_from_config(SWEEPS, "ablation", overrides))
        states = {(c.values["variant"], c.values["seed"]): c for c in status.cells}
        assert states["full", "1"].state == PENDING and states["full", "2"].state == PENDING
        # the failed run it starts again is named beside the launch
        assert f"waiting in the live launch {live.resolve()} (pid {os.getpid()} on " in status_table(status)
        assert f"earlier runs: failed {folders['full-1'].resolve()}" in status_table(status)
        # interleaving-1 (no process holds its lock here: killed before a checkpoint) and interleaving-2 remain
        assert resume_plan(status).jobs == [["variant=interleaving", "seed=1"], ["variant=interleaving", "seed=2"]]
    # a launch of another study (other fixed overrides) leaves this study's cells alone
    with _live_launch(live, ["profile=real", "variant=full", "seed=1,2"]):
        status = study_status(study_from_config(SWEEPS, "ablation", overrides))
        assert {(c.values["variant"], c.values["seed"]): c.state for c in status.cells}["full", "1"] == FAILED


def test_a_slurm_launch_whose_submitter_is_gone_is_live_while_its_jobs_are_queued(
        runs: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    overrides, folders = two_variants(runs)
    live = runs / "ablation" / "multirun" / "2026-01-02_00-00-00"
    # the submitting process wrote its lock and ended (killed, or a login node's session closed); submitit left one
    # folder per job of the array: seed 3 ran and finished, seed 4 is still in the queue
    with _live_launch(live, [*FIXED, "variant=full", "seed=3,4", "hydra/launcher=slurm"]):
        pass
    assert lock_holder(live / "launch.lock") is None
    (live / ".submitit" / "77").mkdir(parents=True)  # submitit's folder of job array 77 (tasks 77_0, 77_1)
    write_job(live / "0", "full", 3)
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "squeue").write_text("#!/bin/sh\necho '77_0|COMPLETED|0|'\necho '77_1|PENDING|0|'\n")
    (bin_dir / "squeue").chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    status = study_status(study_from_config(SWEEPS, "ablation", overrides))
    states = {(c.values["variant"], c.values["seed"]): c for c in status.cells}
    assert states["full", "3"].state == FINISHED and states["full", "4"].state == PENDING
    assert states["full", "4"].pending.startswith(f"waiting in the live launch {live.resolve()} (slurm job 77_1 "
                                                  "still queued or running, since ")
    assert ["variant=full", "seed=4"] not in resume_plan(status).jobs
    # SLURM ended the job without running it (cancelled): nothing will run seed 4, which resume then launches
    (bin_dir / "squeue").write_text("#!/bin/sh\necho '77_0|COMPLETED|0|'\necho '77_1|CANCELLED by 0|0|'\n")
    status = study_status(study_from_config(SWEEPS, "ablation", overrides))
    assert {(c.values["variant"], c.values["seed"]): c.state for c in status.cells}["full", "4"] == MISSING
    assert ["variant=full", "seed=4"] in resume_plan(status).jobs


# Hydra turns a callback's exception into a warning: a lock not taken would go unnoticed but for these tests.
@pytest.mark.parametrize("swept_in", ["config", "command line"])
def test_a_multirun_holds_its_launch_lock_until_its_jobs_end(tmp_path: Path, swept_in: str) -> None:
    """A real Hydra multirun (joblib's worker processes, which get Hydra's callbacks pickled), its values swept by the
    config's sweeper params or on the command line: each job sees the launch's lock held, with what the launch
    runs; after the multirun no process holds it."""
    (tmp_path / "conf").mkdir()
    hydra_cfg = {"callbacks": {"launch_lock": {"_target_": "romnistereo.apps.launch_lock.LaunchLock"}},
                 "sweep": {"dir": str(tmp_path / "sweep"), "subdir": "${hydra.job.num}"}, "launcher": {"n_jobs": 2}}
    if swept_in == "config":
        hydra_cfg["sweeper"] = {"params": {"x": "1,2"}}
    (tmp_path / "conf" / "app.yaml").write_text(yaml.safe_dump({
        "x": 0, "seed": 0, "defaults": ["_self_", {"override hydra/launcher": "joblib"}], "hydra": hydra_cfg}))
    (tmp_path / "app.py").write_text(
        "import json, hydra\nfrom pathlib import Path\nfrom hydra.core.hydra_config import HydraConfig\n"
        "from romnistereo.locks import lock_holder\n"
        "@hydra.main(config_path='conf', config_name='app', version_base='1.3')\n"
        "def main(cfg):\n"
        "    out = Path(HydraConfig.get().runtime.output_dir)\n"
        "    (out / 'seen.json').write_text(json.dumps(lock_holder(out.parent / 'launch.lock')))\n"
        "main()\n")
    swept = ["x=1,2"] if swept_in == "command line" else []
    done = subprocess.run([sys.executable, str(tmp_path / "app.py"), "-m", "--config-dir", str(tmp_path / "conf"),
                           *swept, "seed=7"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "Callback LaunchLock" not in done.stderr, done.stderr[-2000:]
    seen = [json.loads((tmp_path / "sweep" / str(i) / "seen.json").read_text()) for i in (0, 1)]
    for info in seen:
        assert info is not None and info["config_name"] == "app" and info["overrides"] == [*swept, "seed=7"]
        assert info["params"] == ({"x": "1,2"} if swept_in == "config" else {})
        assert info["config_dir"] == str((tmp_path / "conf").resolve()) and info["pid"] != os.getpid()
    assert lock_holder(tmp_path / "sweep" / "launch.lock") is None


def test_resume_with_nothing_left_says_so_and_launches_nothing(runs: Path, capsys: pytest.CaptureFixture[str]
                                                               ) -> None:
    sweep = runs / "ablation" / "multirun" / "t"
    write_job(sweep / "0", "full", 0)
    write_job(sweep / "1", "full", 1)
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["resume", str(SWEEPS / "ablation.yaml"), *FIXED, "variant=full", "seed=0,1"])
    assert exit_info.value.code == 0
    assert "2 finished; nothing launched" in capsys.readouterr().out
    assert not (runs / "studies").exists()


def test_extension_adds_values_to_every_combination_of_the_other_keys(runs: Path) -> None:
    study = study_from_config(SWEEPS, "ablation", [*FIXED, "variant=full,interleaving", "seed=0,1"])
    seeds = extension_cells(study, ["seed=2,3"])
    assert [dict(c) for c in seeds] == [{"variant": v, "seed": s} for v in ("full", "interleaving") for s in "23"]
    channels = extension_cells(study, ["model.base_channel=8"])
    assert study.keys == ("variant", "seed", "model.base_channel")
    assert {dict(c)["model.base_channel"] for c in study.cells} == {"4"}  # the cells so far: the config's C
    assert len(channels) == 4 and {dict(c)["model.base_channel"] for c in channels} == {"8"}
    with pytest.raises(StudyError, match="not Hydra settings"):
        extension_cells(study, ["hydra/launcher=slurm"])


def test_extension_is_recorded_and_counted_once(runs: Path) -> None:
    overrides = [*FIXED, "variant=full", "seed=0"]
    study = study_from_config(SWEEPS, "ablation", overrides)
    study.add_cells(extension_cells(study, ["seed=1"]))
    study.save()
    again = study_from_config(SWEEPS, "ablation", overrides)
    assert [dict(c) for c in again.cells] == [{"variant": "full", "seed": "0"}, {"variant": "full", "seed": "1"}]
    sweep = runs / "ablation" / "multirun"
    write_job(sweep / "a" / "0", "full", 1, omnithings=6.0)
    write_job(sweep / "b" / "0", "full", 1, omnithings=7.0)  # the same cell launched twice: one cell, newest run
    (status_cells := study_status(again).cells)
    assert len(status_cells) == 2 and len(status_cells[1].attempts) == 2


def test_plan_sweeper_reads_plans_and_refuses_swept_overrides(tmp_path: Path) -> None:
    plan = tmp_path / "plan.yaml"
    plan.write_text(yaml.safe_dump({"jobs": [["variant=full", "seed=3"], ["seed=4", "resume=/x"]]}))
    assert read_plan(plan) == [["variant=full", "seed=3"], ["seed=4", "resume=/x"]]
    (tmp_path / "bad.yaml").write_text("jobs: 3\n")
    with pytest.raises(HydraException, match="expected `jobs:` as a list of override lists"):
        read_plan(tmp_path / "bad.yaml")
    sweeper = StudySweeper(plan=str(plan))
    sweeper.config, sweeper.launcher, sweeper.hydra_context = object(), object(), type("C", (), {"config_loader": None})()
    with pytest.raises(HydraException, match="fixed overrides only"):
        sweeper.sweep(["seed=0,1"])


def test_run_lock_marks_a_run_running_until_its_process_lets_go(tmp_path: Path) -> None:
    run = tmp_path / "run"
    assert not run_activity(run).running
    with run_lock(run):
        assert run_activity(run).running
        with pytest.raises(RunLockedError, match="is being trained by another process"):
            with run_lock(run):
                pass
    assert not run_activity(run).running and run_activity(run).started is not None
    # a SIGKILLed holder releases it too
    proc = subprocess.Popen([sys.executable, "-c", "import sys, time; from pathlib import Path; "
                             "from romnistereo.training.liveness import run_lock\n"
                             f"with run_lock(Path({str(run)!r})):\n print('held', flush=True); time.sleep(60)"],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    assert run_activity(run).running
    proc.kill()
    proc.wait()
    assert not run_activity(run).running


def test_error_record_gives_the_exception_line(tmp_path: Path) -> None:
    try:
        raise RuntimeError("CUDA out of memory")
    except RuntimeError as err:
        path = record_failure(tmp_path, err)
    assert "Traceback" in path.read_text() and last_error(tmp_path) == "RuntimeError: CUDA out of memory"
    assert last_error(tmp_path / "none") is None


# -- a whole study of real (tiny) runs ---------------------------------------------------------------------------


def _tiny(root: Path) -> list[str]:
    return [f"paths.data_root={root}", f"data.equirect_size=[{TINY_EQUI[0]},{TINY_EQUI[1]}]",
            f"data.num_invdepth={TINY_N}", "data.num_workers=0", "data.augment=false", "data.val_fraction=0.25",
            "data.max_val_frames=null", "model.iters=2", "trainer=cpu", "precision=fp32", "trainer.max_epochs=2",
            "callbacks=minimal", "callbacks.last_checkpoint.every_n_train_steps=2",
            "trainer.enable_model_summary=false", "data.test_sets=[omnithings]", "logger=csv",
            "+callbacks.fault._target_=faults.CellFaults", "+callbacks.fault.variant=${variant}",
            "+callbacks.fault.seed=${seed}"]


def _mtimes(folder: Path) -> dict[Path, int]:
    return {p: p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}


@pytest.mark.slow
def test_a_sweep_with_a_failed_and_a_killed_job_is_resumed_then_extended(tiny_dataset, runs: Path) -> None:
    root = tiny_dataset("omnithings").parent
    fixed = _tiny(root)
    env = {**os.environ, "PYTHONPATH": f"{REPO / 'tests' / 'helpers'}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    from romnistereo.study.launch import romni_train

    # jobs in order full-0, full-1, interleaving-0, interleaving-1 (basic launcher: one process, so the kill is last)
    first = subprocess.run([*romni_train(), "-m", "--config-dir", str(SWEEPS), "--config-name", "ablation", *fixed,
                            "variant=full,interleaving", "seed=0,1"], cwd=REPO, capture_output=True, text=True,
                           env={**env, "ROMNI_FAIL_CELL": "full:1:2", "ROMNI_KILL_CELL": "interleaving:1:3"},
                           timeout=300)
    assert first.returncode != 0
    study_args = [str(SWEEPS / "ablation.yaml"), *fixed, "variant=full,interleaving", "seed=0,1"]

    def study(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "romnistereo.study.cli", *args], cwd=REPO, capture_output=True,
                              text=True, env=env, timeout=300)

    status = study("status", *study_args, "--json")
    assert status.returncode == 1, status.stderr[-2000:]
    cells = {(c["cell"]["variant"], c["cell"]["seed"]): c for c in json.loads(status.stdout)["cells"]}
    assert {k: c["state"] for k, c in cells.items()} == {("full", "0"): "finished", ("full", "1"): "failed",
                                                         ("interleaving", "0"): "finished",
                                                         ("interleaving", "1"): "killed"}
    assert cells["full", "1"]["detail"] == "RuntimeError: injected failure of full:1 at step 2"
    assert cells["interleaving", "1"]["checkpoint_step"] == 3
    untouched = {k: Path(cells[k]["run_dir"]) for k in (("full", "0"), ("interleaving", "0"), ("full", "1"))}
    before = {k: _mtimes(p) for k, p in untouched.items()}

    resumed = study("resume", *study_args)
    assert resumed.returncode == 0, (resumed.stdout + resumed.stderr)[-3000:]
    assert f"resume variant=interleaving seed=1 in its own folder {cells['interleaving', '1']['run_dir']}" \
        in resumed.stdout
    assert f"({'its run failed'}; {cells['full', '1']['run_dir']} is kept)" in resumed.stdout
    assert {k: _mtimes(p) for k, p in untouched.items()} == before  # finished and failed folders untouched
    after = {(c["cell"]["variant"], c["cell"]["seed"]): c
             for c in json.loads(study("status", *study_args, "--json").stdout)["cells"]}
    assert {c["state"] for c in after.values()} == {"finished"}
    assert after["interleaving", "1"]["run_dir"] == cells["interleaving", "1"]["run_dir"]  # its own folder
    assert after["full", "1"]["run_dir"] != cells["full", "1"]["run_dir"]
    config = yaml.safe_load((Path(after["interleaving", "1"]["run_dir"]) / "config.yaml").read_text())
    assert [r["how"] for r in config["resumes"]] == ["resume"] and config["resumes"][0]["step"] == 3
    # the resumed cell ends where the same cell never stopped ends: the same weights and test metrics
    alone = runs.parent / "alone"
    never = subprocess.run([*romni_train(), "-m", "--config-dir", str(SWEEPS), "--config-name", "ablation", *fixed,
                            "variant=interleaving", "seed=1"], cwd=REPO, capture_output=True, text=True,
                           env={**env, "ROMNI_RUNS_DIR": str(alone)}, timeout=300)
    assert never.returncode == 0, never.stderr[-3000:]
    (reference,) = alone.glob("ablation/multirun/*/0")
    resumed_dir = Path(after["interleaving", "1"]["run_dir"])
    ours = torch.load(resumed_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    theirs = torch.load(reference / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ours["global_step"] == theirs["global_step"]
    assert all(torch.equal(ours["state_dict"][k], v) for k, v in theirs["state_dict"].items())
    assert json.loads((resumed_dir / "metrics.json").read_text()) == \
        json.loads((reference / "metrics.json").read_text())

    again = study("resume", *study_args)
    assert again.returncode == 0 and "4 finished; nothing launched" in again.stdout

    extended = study("extend", *study_args, "--add", "seed=2")
    assert extended.returncode == 0, (extended.stdout + extended.stderr)[-3000:]
    final = json.loads(study("status", *study_args, "--json").stdout)
    assert final["complete"] and len(final["cells"]) == 6
    assert sorted((c["cell"]["variant"], c["cell"]["seed"]) for c in final["cells"] if c["cell"]["seed"] == "2") \
        == [("full", "2"), ("interleaving", "2")]


def _ablation_runs(runs: Path, values: dict[str, list[float]]) -> None:
    sweep = runs / "ablation" / "multirun" / "r"
    job = 0
    for variant, maes in values.items():
        for seed, mae in enumerate(maes):
            write_job(sweep / str(job), variant, seed, omnithings=mae)
            job += 1
    (sweep / "multirun.yaml").write_text(yaml.safe_dump({"hydra": {"overrides": {
        "task": [*FIXED, f"variant={','.join(values)}", "seed=0,1,2"]}}}))


def test_until_resolved_adds_seeds_to_the_open_comparisons_only(runs: Path, capsys: pytest.CaptureFixture[str]
                                                                ) -> None:
    from romnistereo.study.rounds import comparisons, until_resolved

    # all_weighting is far from full (resolved even at alpha / R); zero_context is within the seeds' spread
    _ablation_runs(runs, {"all_weighting": [10.0, 10.4, 10.8], "zero_context": [5.3, 5.0, 5.6],
                          "full": [5.0, 5.4, 5.2]})
    args = [*FIXED, "variant=all_weighting,zero_context,full", "seed=0,1,2"]
    study = study_from_config(SWEEPS, "ablation", args)
    name, found = comparisons(study_status(study))
    assert name == "omnithings/MAE"
    by_variant = {c.variant: c for c in found}
    assert by_variant["all_weighting"].diff == pytest.approx(5.2) and by_variant["all_weighting"].p < 1e-3
    assert by_variant["zero_context"].needed.per_arm > 3
    assert until_resolved(study, max_seeds=7, per_round=2, dry_run=True) == 0
    out = capsys.readouterr().out
    # three seeds now, rounds of two up to seven: R = 3 looks, each at 0.05 / 3
    assert "look 1 of 3 (Holm at alpha / 3 = 0.0167)" in out
    assert "[resolved] all_weighting" in out and "[open] zero_context" in out
    assert "round 1: seeds 3, 4 for zero_context, full (4 runs)" in out
    assert "variant=zero_context seed=3" in out and "variant=all_weighting seed=3" not in out


def test_until_resolved_stops_at_max_seeds_and_keeps_its_plan(runs: Path, capsys: pytest.CaptureFixture[str]
                                                              ) -> None:
    from romnistereo.study.rounds import until_resolved

    _ablation_runs(runs, {"zero_context": [5.3, 5.0, 5.6], "full": [5.0, 5.4, 5.2]})
    args = [*FIXED, "variant=zero_context,full", "seed=0,1,2"]
    assert until_resolved(study_from_config(SWEEPS, "ablation", args), max_seeds=3) == 0
    assert "--max-seeds 3 reached; still unresolved: zero_context" in capsys.readouterr().out
    study = study_from_config(SWEEPS, "ablation", args)
    assert study.until_resolved["looks"] == 1 and len(study.until_resolved["history"]) == 1
    # asked again without new seeds: the look stands, no second look spends alpha again
    assert until_resolved(study, max_seeds=3) == 0
    assert "look 1 of 1 stands" in capsys.readouterr().out
    with pytest.raises(StudyError, match="planned with --max-seeds 3"):
        until_resolved(study_from_config(SWEEPS, "ablation", args), max_seeds=9)


def test_study_report_leads_with_the_cells(runs: Path, tmp_path: Path) -> None:
    overrides, _ = two_variants(runs)
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["report", str(SWEEPS / "ablation.yaml"), *overrides, "--out", str(tmp_path / "report")])
    assert exit_info.value.code == 0
    page = (tmp_path / "report" / "index.html").read_text()
    status = page[page.index('id="status"'):page.index("</section>", page.index('id="status"'))]
    assert "6 cells" in status and "not complete" in status
    assert 'data-cell-count="missing">1 missing' in status and 'data-cell-count="failed">1 failed' in status
    assert "variant=interleaving seed=2" in status and "ValueError: loss is nan at step 12" in status
    doc = json.loads((tmp_path / "report" / "report.json").read_text())
    assert doc["study"]["totals"]["killed"] == 2 and not doc["study"]["complete"]
    assert len(doc["runs"]) == 5  # the study's five runs; the run of another study is not reported


def test_a_requeued_array_task_waiting_in_the_queue_is_running(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                                               ) -> None:
    # submitit submits a sweep as a job array: squeue lists the task as <array job id>_<task id>
    for key, value in {"SLURM_NTASKS": "1", "SLURM_JOB_ID": "130", "SLURM_ARRAY_JOB_ID": "123",
                       "SLURM_ARRAY_TASK_ID": "4", "SLURM_JOB_NAME": "ablation"}.items():
        monkeypatch.setenv(key, value)
    run = tmp_path / "run"
    with run_lock(run):
        pass
    assert json.loads((run / "run.lock").read_text())["slurm_job"] == "123_4"
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "squeue").write_text("#!/bin/sh\necho '123_4|PENDING|1|'\n")
    (bin_dir / "squeue").chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    activity = run_activity(run)
    assert activity.running and activity.queued == "slurm job 123_4 PENDING"
    (bin_dir / "squeue").write_text("#!/bin/sh\necho '123_4|COMPLETED|1|'\n")
    assert not run_activity(run).running
