"""The SLURM batch task this process may be (the tag that names its run folder, how often it was requeued) and
what ``squeue`` says of a job."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Sequence


#: squeue states of a job that may still produce a result (requeued jobs pass through PENDING/REQUEUED).
ACTIVE_STATES = frozenset({"PENDING", "CONFIGURING", "RUNNING", "COMPLETING", "REQUEUED", "REQUEUE_FED",
                           "REQUEUE_HOLD", "RESIZING", "SUSPENDED", "SIGNALING", "STAGE_OUT", "STOPPED",
                           "PREEMPTED", "RESV_DEL_HOLD", "SPECIAL_EXIT"})


def is_active(state: str) -> bool:
    """Whether an ``squeue`` state (``PENDING``, ``CANCELLED by 0``, ...) is one of a job SLURM will still run."""
    words = state.split()
    return bool(words) and words[0] in ACTIVE_STATES


def slurm_job_id() -> str | None:
    """The id ``squeue`` lists this process's job under (``<array job id>_<task id>`` for an array task), or None
    outside a SLURM batch task."""
    env = os.environ
    if "SLURM_NTASKS" not in env or env.get("SLURM_JOB_NAME") in ("bash", "interactive"):
        return None
    if env.get("SLURM_ARRAY_JOB_ID") and env.get("SLURM_ARRAY_TASK_ID"):
        return f"{env['SLURM_ARRAY_JOB_ID']}_{env['SLURM_ARRAY_TASK_ID']}"
    return env.get("SLURM_JOB_ID") or None


def slurm_job_tag() -> str | None:
    """``slurm_<job id>`` (``slurm_<array job id>_<task id>`` for an array task) when this process is a SLURM batch
    task (what Lightning's ``SLURMEnvironment`` detects: ``SLURM_NTASKS`` set, the job not named 'bash' or
    'interactive'); None otherwise. A requeued job keeps its id, so its run folder survives the requeue."""
    job = slurm_job_id()
    return f"slurm_{job}" if job else None


def slurm_restart_count() -> int:
    """How often SLURM has restarted (requeued) this job: ``SLURM_RESTART_COUNT``, 0 outside SLURM."""
    try:
        return int(os.environ.get("SLURM_RESTART_COUNT", "0") or 0) if slurm_job_tag() else 0
    except ValueError:
        return 0


def squeue_states(job_ids: Sequence[str]) -> dict[str, tuple[str, int]]:
    """``{job id: (state, restart count)}`` for the jobs ``squeue`` still knows (``<array id>_<task>`` for array
    tasks); empty when ``squeue`` fails."""
    if not job_ids:
        return {}
    cmd = ["squeue", "--noheader", "--array", "--states=all", "--jobs", ",".join(sorted(set(job_ids))),
           "--Format=JobArrayID:|,State:|,RestartCnt:|"]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=60).stdout
    except (OSError, subprocess.SubprocessError):
        return {}
    states: dict[str, tuple[str, int]] = {}
    for line in out.splitlines():
        fields = [f.strip() for f in line.split("|")]
        if len(fields) >= 3 and fields[0]:
            states[fields[0]] = (fields[1], int(fields[2]) if fields[2].isdigit() else 0)
    return states
