"""Whether a run is alive, and why it stopped: the run lock and the error record of a run folder.

A training process holds an exclusive ``flock`` on ``<run>/run.lock`` while it runs (rank 0 only). The kernel drops
the lock when the process ends in any way (an exception, SIGKILL, a node failure on a shared file system that
supports locks), so "the lock is held" means "a process is running this run" with no stale state to clean up. The
file also names the SLURM job the process ran in: a requeued job waiting in the queue holds no lock but is still
alive. A run that raised writes ``<run>/error.log`` (the traceback); a killed run writes nothing. The process that
launches a multirun holds ``<sweep dir>/launch.lock`` in the same way while its jobs run, so the jobs it has not
started yet are told from cells nobody launched.
"""

from __future__ import annotations

import traceback
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path

from romnistereo.atomic import write_text
from romnistereo.locks import LockHeldError, hold_lock, lock_holder, lock_record
from romnistereo.training.slurm import is_active, slurm_job_id, squeue_states

LOCK_FILE = "run.lock"
ERROR_LOG = "error.log"

class RunLockedError(LockHeldError):
    """The run is being trained by another process (it holds the run's lock)."""


def run_lock(run_dir: Path) -> AbstractContextManager[None]:
    """Hold ``<run>/run.lock`` while the run trains; the file records pid, host, start time, SLURM job.

    Raises:
        RunLockedError: another process holds the lock (the same run started twice).
    """
    path = run_dir / LOCK_FILE
    return hold_lock(path, {"slurm_job": slurm_job_id()},
                     f"{run_dir} is being trained by another process (it holds {path}); wait for it, or stop it "
                     "before resuming this run", RunLockedError)


@dataclass(frozen=True)
class Activity:
    """What a run folder says about a process running it."""

    running: bool
    #: Where the run was last started: unix time (None: never under the lock).
    started: float | None
    #: ``slurm job <id> <STATE>`` when a SLURM job that runs this run is still queued or running, else empty.
    queued: str = ""


def run_activity(run_dir: Path) -> Activity:
    """Whether a process holds the run's lock now, or a SLURM job will run it again (queued after a requeue)."""
    path = run_dir / LOCK_FILE
    if not path.is_file():
        return Activity(False, None)
    try:
        if lock_holder(path) is not None:
            return Activity(True, path.stat().st_mtime)
        info = lock_record(path)
        if info is None:
            return Activity(False, None)
        started = info.get("started")
        started = float(started) if isinstance(started, (int, float)) else path.stat().st_mtime
    except OSError:
        return Activity(False, None)
    job = info.get("slurm_job")
    state = squeue_states([str(job)]).get(str(job), ("",))[0] if job else ""
    if is_active(state):
        return Activity(True, started, f"slurm job {job} {state.split()[0]}")
    return Activity(False, started)


def record_failure(run_dir: Path, error: BaseException) -> Path:
    """Write the traceback of ``error`` to ``<run>/error.log`` (replacing an earlier attempt's); return its path."""
    path = run_dir / ERROR_LOG
    text = "".join(traceback.format_exception(type(error), error, error.__traceback__))
    write_text(path, text)
    return path


def last_error(run_dir: Path) -> str | None:
    """The last line of ``<run>/error.log`` (the exception and its message), or None without one."""
    path = run_dir / ERROR_LOG
    try:
        lines = [line.strip() for line in path.read_text(errors="replace").splitlines() if line.strip()]
    except OSError:
        return None
    return lines[-1] if lines else f"{ERROR_LOG} is empty"
