"""What the Hydra apps share: where the configs are, run-folder resolvers (SLURM-aware), checkpoint lookup."""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Callable
from pathlib import Path

import yaml
from hydra.errors import CompactHydraException
from omegaconf import OmegaConf
from omegaconf.errors import InterpolationResolutionError

from romnistereo.data.loading import available_cpus
from romnistereo.training.lineage import (
    RUN_CONFIG,
    RunFolderError,
    newest_checkpoint,
    resolve_checkpoint,
    run_dir_of,
)

#: The package holding the Hydra configs: the project's conf/ folder, installed under this name by the wheel and by
#: the editable install alike (see setup.py).
CONF_PACKAGE = "romnistereo.conf"


def config_path() -> str:
    """The apps' primary Hydra config path, ``pkg://romnistereo.conf``.

    Users add config folders with ``--config-dir DIR`` or ``hydra.searchpath=[file://DIR]``; ``--config-path``
    replaces the primary path.

    Raises:
        RunFolderError: the package is not importable (an install that does not map conf/: reinstall).
    """
    if importlib.util.find_spec(CONF_PACKAGE) is None:
        raise RunFolderError(
            f"the package {CONF_PACKAGE} (the Hydra configs) is not installed; reinstall romnistereo "
            "(pip install -e . in its checkout, or pip install the wheel)"
        )
    return f"pkg://{CONF_PACKAGE}"


def latest_finished_run(runs_dir: str | os.PathLike, task_name: str, seed: int | None = None) -> Path:
    """The newest run folder of ``task_name`` under ``runs_dir`` that finished (has metrics.json and last.ckpt);
    with ``seed``, the newest of those whose ``config.yaml`` has that seed.

    Sweeps use it so that a finetune job finds its pretrain parent without hand-editing (``latest:<task_name>``,
    ``latest:<task_name>:seed=<n>``).
    """
    base = Path(runs_dir).expanduser() / task_name
    candidates = [p.parent.parent for p in base.glob("**/checkpoints/last.ckpt") if (p.parent.parent / "metrics.json").is_file()]
    if seed is not None:
        candidates = [p for p in candidates if _run_seed(p) == seed]
    if not candidates:
        which = f"'{task_name}' run" + ("" if seed is None else f" with seed={seed}")
        raise RunFolderError(
            f"{base}: no finished {which} (a folder with checkpoints/last.ckpt and metrics.json); "
            f"run that stage first or pass init_from=<checkpoint or run folder>"
        )
    return max(candidates, key=lambda p: (p / "metrics.json").stat().st_mtime)


def _run_seed(run_dir: Path) -> int | None:
    config = run_dir / RUN_CONFIG
    if not config.is_file():
        return None
    seed = (yaml.safe_load(config.read_text()) or {}).get("seed")
    return int(seed) if seed is not None else None


def resolve_init_source(source: str, runs_dir: str | os.PathLike) -> Path:
    """``latest:<task>`` / ``latest:<task>:seed=<n>`` -> that task's newest finished run folder (of that seed);
    anything else is a path."""
    text = str(source)
    if text.startswith("latest:"):
        task, _, option = text.split(":", 1)[1].partition(":")
        if not option:
            return latest_finished_run(runs_dir, task)
        key, _, value = option.partition("=")
        if key != "seed" or not value.strip().lstrip("-").isdigit():
            raise RunFolderError(f"init_from={text}: expected latest:<task> or latest:<task>:seed=<whole number>")
        return latest_finished_run(runs_dir, task, seed=int(value))
    return Path(text).expanduser()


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


def _unset(resume: object) -> bool:
    return resume in (None, "", "None", "null")


def _run_dir_resolver(resume: object, default: str) -> str:
    if _unset(resume):
        tag = slurm_job_tag()
        # Under SLURM the folder is named by the job, not the start time: a requeued job finds it again.
        return str(Path(default).parent / tag) if tag else default
    newest_checkpoint(str(resume))  # fail early and clearly when there is nothing to resume
    return str(run_dir_of(str(resume)))


def _sweep_subdir_resolver(resume: object, job_num: object) -> str:
    # An absolute subdir replaces the sweep folder (os.path.join): a resuming job writes into its own run folder.
    if _unset(resume):
        return str(job_num)
    newest_checkpoint(str(resume))
    return str(run_dir_of(str(resume)))


def _restart_tag(resume: object) -> str | None:
    from datetime import datetime

    if not _unset(resume):
        return f"resume_{datetime.now():%Y-%m-%d_%H-%M-%S}"
    restarts = slurm_restart_count()
    return f"requeue_{restarts}" if restarts else None


def _hydra_subdir_resolver(resume: object) -> str:
    # A resumed or requeued run keeps its first .hydra/ and records the new part's config beside it.
    tag = _restart_tag(resume)
    return ".hydra" if tag is None else f".hydra/{tag}_{os.getpid()}"


def _log_version_resolver(resume: object) -> str:
    # A resumed run logs into a new sub-folder: CSVLogger would otherwise truncate the first part's metrics.csv.
    return _restart_tag(resume) or ""


def _wandb_offline_resolver() -> bool:
    # WANDB_MODE unset means offline; WANDB_MODE=online is the explicit opt-in to upload.
    return os.environ.get("WANDB_MODE", "offline") != "online"


class LauncherConfigError(InterpolationResolutionError, CompactHydraException):
    """A launcher key that cannot resolve: Hydra prints its message only (a compact error), as for a bad
    override, since it is raised before any job runs."""


def _slurm_tasks_resolver(devices: object) -> int:
    # sbatch needs a number of tasks per node; -1 / "auto" (all visible GPUs) only exists once the job runs.
    try:
        tasks = int(str(devices))
    except ValueError:
        tasks = -1
    if tasks < 1:
        raise LauncherConfigError(
            f"hydra/launcher=slurm needs trainer.devices as a GPU count per node (one SLURM task each), got "
            f"{devices!r}: set trainer.devices=<GPUs per node>, e.g. trainer.devices=4")
    return tasks


def register_launchers() -> None:
    """Register the project's Hydra plugins, ``hydra/sweeper=study`` (:mod:`romnistereo.apps.study_sweeper`) and
    ``hydra/launcher=slurm`` (:mod:`romnistereo.apps.slurm_launcher`, only with the ``slurm`` extra), with Hydra,
    which otherwise finds plugins only by listing ``hydra_plugins`` folders (that misses an editable install)."""
    from hydra.core.plugins import Plugins
    from hydra_plugins.romnistereo_study.sweeper import RomniStudySweeper

    Plugins.instance().register(RomniStudySweeper)
    try:
        from hydra_plugins.romnistereo_slurm.launcher import RomniSlurmLauncher
    except ImportError:
        return
    Plugins.instance().register(RomniSlurmLauncher)


def register_resolvers() -> None:
    """Register the ``romni_*`` OmegaConf resolvers the configs use (idempotent)."""
    resolvers: dict[str, Callable[..., object]] = {
        "romni_run_dir": _run_dir_resolver,
        "romni_hydra_subdir": _hydra_subdir_resolver,
        "romni_sweep_subdir": _sweep_subdir_resolver,
        "romni_uid": lambda: str(os.getpid()),
        "romni_log_version": _log_version_resolver,
        "romni_wandb_offline": _wandb_offline_resolver,
        "romni_slurm_tasks": _slurm_tasks_resolver,
        "romni_cpus": available_cpus,
    }
    for name, fn in resolvers.items():
        if not OmegaConf.has_resolver(name):
            OmegaConf.register_new_resolver(name, fn, use_cache=True)
