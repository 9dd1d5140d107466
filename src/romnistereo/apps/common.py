"""What the Hydra apps share: where the configs are, the run-folder resolvers (SLURM-aware), the launcher plugin."""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Callable
from pathlib import Path

from hydra.errors import CompactHydraException
from omegaconf import OmegaConf
from omegaconf.errors import InterpolationResolutionError

from romnistereo.data.loading import available_cpus
from romnistereo.training.lineage import RunFolderError, newest_checkpoint, run_dir_of
from romnistereo.training.slurm import slurm_job_tag, slurm_restart_count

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


def _unset(resume: object) -> bool:
    return resume in (None, "", "None", "null")


def _run_dir_resolver(resume: object, default: str) -> str:
    if _unset(resume):
        tag = slurm_job_tag()
        # Under SLURM the folder is named by the job, not the start time: a requeued job finds it again.
        return str(Path(default).parent / tag) if tag else default
    newest_checkpoint(str(resume))  # fail early and clearly when there is nothing to resume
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
    """Register ``hydra/launcher=slurm``'s launcher (:mod:`romnistereo.apps.slurm_launcher`) with Hydra, which
    otherwise finds plugins only by listing ``hydra_plugins`` folders (that misses an editable install). Nothing
    without the ``slurm`` extra."""
    try:
        from hydra_plugins.romnistereo_slurm.launcher import RomniSlurmLauncher
    except ImportError:
        return
    from hydra.core.plugins import Plugins

    Plugins.instance().register(RomniSlurmLauncher)


def register_resolvers() -> None:
    """Register the ``romni_*`` OmegaConf resolvers the configs use (idempotent)."""
    resolvers: dict[str, Callable[..., object]] = {
        "romni_run_dir": _run_dir_resolver,
        "romni_hydra_subdir": _hydra_subdir_resolver,
        "romni_uid": lambda: str(os.getpid()),
        "romni_log_version": _log_version_resolver,
        "romni_wandb_offline": _wandb_offline_resolver,
        "romni_slurm_tasks": _slurm_tasks_resolver,
        "romni_cpus": available_cpus,
    }
    for name, fn in resolvers.items():
        if not OmegaConf.has_resolver(name):
            OmegaConf.register_new_resolver(name, fn, use_cache=True)
