"""``hydra/launcher=slurm``: Hydra's submitit SLURM launcher, waiting on its jobs as SLURM reports them.

The jobs are submitted as the plugin submits them (one array, the same sbatch keys). What differs is the wait:

- a job that requeued itself (:class:`~romnistereo.training.callbacks.RequeueOnSignal`) is still running: the
  submitting command prints one line per requeue and waits on;
- a job that ends without a result (``scancel``, a node failure, an exit before submitit could write a result) is
  named in one line with its state and log, instead of being waited on forever (a cluster without ``sacct``) or
  raised as a traceback. The command then exits 1, after the other jobs have finished.

Job states come from ``squeue`` (it keeps finished jobs for the cluster's MinJobAge); ``sacct`` is not needed.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hydra.core.singleton import Singleton
from hydra.core.utils import JobReturn, filter_overrides
from hydra_plugins.hydra_submitit_launcher.config import BaseQueueConf
from hydra_plugins.hydra_submitit_launcher.submitit_launcher import SlurmLauncher as _PluginSlurmLauncher

from romnistereo.training.slurm import ACTIVE_STATES, squeue_states
from omegaconf import OmegaConf, open_dict

log = logging.getLogger(__name__)

# Seconds a job may be gone or finished without a result file before it counts as ended without one (a result
# can land on a shared file system a little after the job's end).
RESULT_GRACE_S = 20.0


def _last_error_line(path: Path) -> str:
    """The job's own one-line error (``romni-train: error: ...``) from its stderr log, if it printed one."""
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    errors = [line.strip() for line in lines if ": error: " in line and line.startswith("romni-train")]
    return errors[-1] if errors else ""


class SlurmLauncher(_PluginSlurmLauncher):
    """Hydra's submitit ``SlurmLauncher`` whose wait follows SLURM's job states (module docstring)."""

    def launch(self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int) -> Sequence[JobReturn]:
        import submitit

        assert self.config is not None
        params = dict(self.params)
        folder = params.pop("submitit_folder")
        executor = submitit.AutoExecutor(folder=folder, cluster="slurm",
                                         slurm_max_num_timeout=params.pop("max_num_timeout"))
        shared = set(OmegaConf.structured(BaseQueueConf).keys())
        executor.update_parameters(**{k if k in shared else f"slurm_{k}": v for k, v in params.items()})

        sweep_dir = Path(str(self.config.hydra.sweep.dir))
        sweep_dir.mkdir(parents=True, exist_ok=True)
        log.info(f"Submitit 'slurm' sweep output dir : {sweep_dir}")
        nums = [initial_job_idx + i for i in range(len(job_overrides))]
        for num, overrides in zip(nums, job_overrides):
            log.info(f"\t#{num} : {' '.join(filter_overrides(overrides))}")
        jobs = executor.map_array(self, [list(o) for o in job_overrides], ["hydra.sweep.dir"] * len(nums), nums,
                                  [f"job_id_for_{n}" for n in nums], [Singleton.get_state()] * len(nums))
        folders = [self._run_folder(sweep_dir, num) for num in nums]
        return self._wait(jobs, nums, folders)

    def _run_folder(self, sweep_dir: Path, num: int) -> str:
        """The job's run folder as its sweep config names it (``hydra.sweep.subdir``, by default the job number)."""
        assert self.config is not None
        cfg = self.config.copy()
        try:
            with open_dict(cfg):
                cfg.hydra.job.num = num
            return str(sweep_dir / str(cfg.hydra.sweep.subdir))
        except Exception:  # a subdir that needs the job's own overrides: name the sweep folder instead
            return f"{sweep_dir}/<job {num}>"

    def _wait(self, jobs: Sequence[Any], nums: Sequence[int], folders: Sequence[str]) -> list[JobReturn]:
        """Each job's JobReturn, in order; one line per requeue; exit 1 when a job ended without a result."""
        pending = set(range(len(jobs)))
        restarts = [0] * len(jobs)
        ended_since: dict[int, float] = {}
        lost: dict[int, str] = {}
        start = next_poll = time.monotonic()
        while pending:
            for i in sorted(pending):
                if jobs[i].paths.result_pickle.exists():
                    pending.discard(i)
            now = time.monotonic()
            if pending and now >= next_poll:
                states = squeue_states([jobs[i].job_id for i in pending])
                for i in sorted(pending):
                    job_id = jobs[i].job_id
                    state, count = states.get(job_id, ("", restarts[i]))
                    state = state.split()[0] if state else ""
                    if count > restarts[i]:
                        restarts[i] = count
                        print(f"romni-train: job {job_id} (#{nums[i]}) was requeued (restart {count}); it continues "
                              f"in {folders[i]}", flush=True)
                    if state in ACTIVE_STATES:
                        ended_since.pop(i, None)
                        continue
                    first = ended_since.setdefault(i, now)
                    if now - first < RESULT_GRACE_S or jobs[i].paths.result_pickle.exists():
                        continue
                    pending.discard(i)
                    lost[i] = self._ended_line(jobs[i], nums[i], folders[i], state)
                # Poll SLURM every 2 s at first, then less often (at most every 30 s) as the wait grows long.
                next_poll = now + min(30.0, 2.0 + (now - start) / 20.0)
            if pending:
                time.sleep(1.0)
        if lost:
            for i in sorted(lost):
                print(lost[i], file=sys.stderr, flush=True)
            raise SystemExit(1)
        return [job.results()[0] for job in jobs]

    @staticmethod
    def _ended_line(job: Any, num: int, folder: str, state: str) -> str:
        """One line naming a job that ended without a result, what SLURM says of it and what to do."""
        if state.startswith("CANCELLED"):
            return (f"romni-train: job {job.job_id} (#{num}) was cancelled; its run folder {folder} keeps its "
                    f"checkpoints: continue it with romni-train resume={folder}")
        said = _last_error_line(job.paths.stderr)
        what = f"ended {state}" if state else "left the queue"
        return (f"romni-train: job {job.job_id} (#{num}) {what} without a result"
                + (f": {said}" if said else "") + f" (log: {job.paths.stderr})")
