"""What a SLURM job does after its requeue save, and what the submitting side prints while it waits, without a
SLURM (stub ``scontrol`` / ``squeue`` on PATH); tests/test_slurm_real.py runs the same on a real one."""

from __future__ import annotations

import os
import signal
from pathlib import Path
from types import SimpleNamespace

import pytest

from romnistereo.training.callbacks import JobRequeued, RequeueFailed, RequeueOnSignal


def _stub(tmp_path: Path, name: str, script: str) -> None:
    stub = tmp_path / "bin"
    stub.mkdir(exist_ok=True)
    (stub / name).write_text("#!/bin/sh\n" + script)
    (stub / name).chmod(0o755)


def _signalled_trainer(tmp_path: Path) -> SimpleNamespace:
    """A trainer at step 7 of 16, mid-epoch; ``saved`` lists (path, epochs counted processed) of each save."""
    epoch = SimpleNamespace(current=SimpleNamespace(processed=1), total=SimpleNamespace(processed=1))
    saved: list[tuple[Path, int]] = []
    return SimpleNamespace(strategy=SimpleNamespace(reduce_boolean_decision=lambda flag, all: flag),
                           default_root_dir=str(tmp_path / "run"), is_global_zero=True, global_step=7,
                           max_steps=16, max_epochs=2, current_epoch=0, should_stop=False,
                           fit_loop=SimpleNamespace(epoch_progress=epoch, epoch_loop=SimpleNamespace(
                               batch_progress=SimpleNamespace(is_last_batch=False))),
                           save_checkpoint=lambda path: saved.append((path, epoch.current.processed)), saved=saved)


def _signal_and_stop(callback: RequeueOnSignal, trainer: SimpleNamespace) -> None:
    callback._handler(signal.SIGUSR1, None)
    callback.on_train_batch_end(trainer)
    # The batch ends as any other (its log row is written after this hook); the loop then stops.
    assert trainer.should_stop and trainer.saved == []


@pytest.fixture
def slurm_job(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PATH", f"{tmp_path / 'bin'}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setenv("SLURM_JOB_ID", "77")
    monkeypatch.delenv("SLURM_ARRAY_JOB_ID", raising=False)


def test_a_requeued_job_ends_its_process_without_a_result(tmp_path: Path, slurm_job: None) -> None:
    _stub(tmp_path, "scontrol", f'echo "$@" > {tmp_path / "args"}\n')
    callback, trainer = RequeueOnSignal(signal.SIGUSR1), _signalled_trainer(tmp_path)
    _signal_and_stop(callback, trainer)
    # A SystemExit (status 0): submitit writes no result for it, Hydra's job runner does not catch it.
    with pytest.raises(JobRequeued) as exit_:
        callback.on_train_epoch_end(trainer, None)
    assert isinstance(exit_.value, SystemExit) and not isinstance(exit_.value, Exception) and exit_.value.code == 0
    # Saved as the mid-epoch state it is (the epoch-end hooks run with the epoch counted processed), then restored.
    assert trainer.saved == [(tmp_path / "run" / "checkpoints" / "requeue.ckpt", 0)]
    assert trainer.fit_loop.epoch_progress.current.processed == trainer.fit_loop.epoch_progress.total.processed == 1
    assert (tmp_path / "args").read_text().split() == ["requeue", "77"]
    trainer.should_stop = False
    callback.on_train_batch_end(trainer)  # no new signal: training goes on
    callback.on_train_epoch_end(trainer, None)  # a real epoch end: nothing saved, nothing requeued
    assert not trainer.should_stop and len(trainer.saved) == 1


def test_a_signal_on_the_last_step_lets_the_run_finish(tmp_path: Path, slurm_job: None) -> None:
    _stub(tmp_path, "scontrol", f'echo "$@" > {tmp_path / "args"}\n')
    callback, trainer = RequeueOnSignal(signal.SIGUSR1), _signalled_trainer(tmp_path)
    trainer.global_step = 16
    callback._handler(signal.SIGUSR1, None)
    callback.on_train_batch_end(trainer)
    callback.on_train_epoch_end(trainer, None)
    assert not trainer.should_stop and trainer.saved == [] and not (tmp_path / "args").exists()


def test_a_failed_requeue_stops_the_run_untested(tmp_path: Path, slurm_job: None) -> None:
    _stub(tmp_path, "scontrol", "echo 'scontrol: error: Requeue of job is disabled' >&2\nexit 1\n")
    callback, trainer = RequeueOnSignal(signal.SIGUSR1), _signalled_trainer(tmp_path)
    _signal_and_stop(callback, trainer)
    with pytest.raises(RequeueFailed) as exit_:
        callback.on_train_epoch_end(trainer, None)
    assert str(exit_.value.code) == (f"romni-train: error: scontrol requeue 77 failed (exit status 1): the run stopped "
                                     f"at step 7 after saving checkpoints/requeue.ckpt, untested; continue it with "
                                     f"romni-train resume={tmp_path / 'run'}")
    assert trainer.saved == [(tmp_path / "run" / "checkpoints" / "requeue.ckpt", 0)]


def _fake_job(tmp_path: Path, job_id: str) -> SimpleNamespace:
    folder = tmp_path / "submitit" / job_id
    folder.mkdir(parents=True)
    (folder / f"{job_id}_0_log.err").write_text("romni-train: error: cluster.requeue_signal=SIGFOO: expected ...\n")
    return SimpleNamespace(job_id=job_id, paths=SimpleNamespace(result_pickle=folder / "result.pkl",
                                                                stderr=folder / f"{job_id}_0_log.err"),
                           results=lambda: ["returned"])


def test_the_wait_notes_requeues_and_names_jobs_that_ended_without_a_result(
        tmp_path: Path, slurm_job: None, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher", reason="pip install -e '.[slurm]'")
    from romnistereo.apps import slurm_launcher

    # squeue as SLURM answers it: job 5 requeued once and running, then cancelled; job 6 failed with its own error.
    calls = tmp_path / "calls"
    _stub(tmp_path, "squeue", f'n=$(cat {calls} 2>/dev/null || echo 0); echo $((n+1)) > {calls}\n'
                              'if [ "$n" = 0 ]; then echo "5|RUNNING|1|"; else echo "5|CANCELLED by 0|1|"; fi\n'
                              'echo "6|FAILED|0|"\n')
    monkeypatch.setattr(slurm_launcher, "RESULT_GRACE_S", 0.0)
    jobs = [_fake_job(tmp_path, "5"), _fake_job(tmp_path, "6"), _fake_job(tmp_path, "7")]
    jobs[2].paths.result_pickle.write_bytes(b"done")  # job 7 finished with a result
    launcher = slurm_launcher.SlurmLauncher.__new__(slurm_launcher.SlurmLauncher)
    with pytest.raises(SystemExit) as exit_:
        launcher._wait(jobs, [0, 1, 2], ["/runs/0", "/runs/1", "/runs/2"])
    assert exit_.value.code == 1
    out, err = capsys.readouterr()
    assert out.splitlines() == ["romni-train: job 5 (#0) was requeued (restart 1); it continues in /runs/0"]
    assert err.splitlines() == [
        "romni-train: job 5 (#0) was cancelled; its run folder /runs/0 keeps its checkpoints: continue it with "
        "romni-train resume=/runs/0",
        "romni-train: job 6 (#1) ended FAILED without a result: romni-train: error: cluster.requeue_signal=SIGFOO: "
        f"expected ... (log: {jobs[1].paths.stderr})"]

    # Every job with a result: their results, in order, and nothing printed.
    for job in jobs:
        job.paths.result_pickle.write_bytes(b"done")
    assert launcher._wait(jobs, [0, 1, 2], ["/runs/0", "/runs/1", "/runs/2"]) == ["returned"] * 3
    assert capsys.readouterr() == ("", "")
