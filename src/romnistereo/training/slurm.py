"""The SLURM batch task this process may be: the tag that names its run folder and how often it was requeued."""

from __future__ import annotations

import os


def slurm_job_tag() -> str | None:
    """``slurm_<job id>`` (``slurm_<array job id>_<task id>`` for an array task) when this process is a SLURM batch
    task (what Lightning's ``SLURMEnvironment`` detects: ``SLURM_NTASKS`` set, the job not named 'bash' or
    'interactive'); None otherwise. A requeued job keeps its id, so its run folder survives the requeue."""
    env = os.environ
    if "SLURM_NTASKS" not in env or env.get("SLURM_JOB_NAME") in ("bash", "interactive"):
        return None
    if env.get("SLURM_ARRAY_JOB_ID") and env.get("SLURM_ARRAY_TASK_ID"):
        return f"slurm_{env['SLURM_ARRAY_JOB_ID']}_{env['SLURM_ARRAY_TASK_ID']}"
    job = env.get("SLURM_JOB_ID")
    return f"slurm_{job}" if job else None


def slurm_restart_count() -> int:
    """How often SLURM has restarted (requeued) this job: ``SLURM_RESTART_COUNT``, 0 outside SLURM."""
    try:
        return int(os.environ.get("SLURM_RESTART_COUNT", "0") or 0) if slurm_job_tag() else 0
    except ValueError:
        return 0
