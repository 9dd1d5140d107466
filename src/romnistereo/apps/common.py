"""What the Hydra apps share: where the configs are, the run-folder resolvers (SLURM-aware), the launcher plugin,
the inference apps' keys and output guard, and the one-line report of the user's errors."""

from __future__ import annotations

import functools
import importlib.util
import os
import sys
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, TypeVar

from hydra.errors import CompactHydraException, HydraException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import InterpolationResolutionError, OmegaConfBaseException
from torch import nn

from romnistereo.data.io import DataFileError
from romnistereo.data.loading import available_cpus
from romnistereo.geometry import ConfigError
from romnistereo.inference import InferenceError, InferenceSpec, load_for_inference
from romnistereo.model.official import CheckpointMismatchError
from romnistereo.training.lineage import RunFolderError, newest_checkpoint, run_dir_of
from romnistereo.training.liveness import RunLockedError
from romnistereo.training.slurm import slurm_job_tag, slurm_restart_count

#: The package holding the Hydra configs: the project's conf/ folder, installed under this name by the wheel and by
#: the editable install alike (see setup.py).
CONF_PACKAGE = "romnistereo.conf"

T = TypeVar("T")


class OutputExistsError(FileExistsError):
    """An output that would overwrite earlier results; the message names the files and ``overwrite=true``."""


#: Errors of the user's input: the apps print the message alone (no traceback) and exit with status 2.
USER_ERRORS: tuple[type[BaseException], ...] = (
    InferenceError,
    OutputExistsError,
    RunFolderError,
    DataFileError,
    ConfigError,
    CheckpointMismatchError,
    RunLockedError,
)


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


def load_from_config(cfg: DictConfig) -> tuple[nn.Module, InferenceSpec]:
    """:func:`load_for_inference` with the apps' keys: ``ckpt_path``, ``device``, ``model.iters`` and the
    ``data.equirect_size`` / ``data.num_invdepth`` / ``data.phi_deg`` overrides (null: the checkpoint's)."""
    return load_for_inference(
        require(cfg, "ckpt_path", "a run folder, one of our .ckpt files or an official .pth"),
        device=cfg.get("device"),
        iters=OmegaConf.select(cfg, "model.iters", default=None),
        equirect_size=OmegaConf.select(cfg, "data.equirect_size", default=None),
        num_invdepth=OmegaConf.select(cfg, "data.num_invdepth", default=None),
        phi_deg=OmegaConf.select(cfg, "data.phi_deg", default=None),
        backend=str(OmegaConf.select(cfg, "model.backend", default="auto")),
    )


def require(cfg: DictConfig, key: str, what: str) -> Any:
    """``cfg[key]``, or an :class:`InferenceError` saying how to pass it when it is missing (``???``) or null."""
    if OmegaConf.is_missing(cfg, key) or cfg.get(key) in (None, ""):
        raise InferenceError(f"{key} is required: pass {key}=<{what}> on the command line")
    return cfg[key]


def guard_outputs(paths: Iterable[Path], overwrite: bool) -> None:
    """Refuse to replace existing result files unless ``overwrite``."""
    existing = [p for p in paths if p.exists()]
    if existing and not overwrite:
        shown = ", ".join(str(p) for p in existing[:5]) + (f" (+{len(existing) - 5} more)" if len(existing) > 5 else "")
        raise OutputExistsError(
            f"{len(existing)} output file(s) already exist: {shown}; pick another output_dir or pass overwrite=true "
            "to replace them"
        )


def report_errors(prog: str) -> Callable[[Callable[..., T]], Callable[..., T]]:
    """Decorate an app's Hydra task: user errors print ``prog: error: message`` (no traceback) and exit 2.

    Hydra would otherwise print its own partial traceback; ``HYDRA_FULL_ERROR=1`` still shows everything.
    """

    def wrap(fn: Callable[..., T]) -> Callable[..., T]:
        @functools.wraps(fn)
        def inner(*args: Any, **kwargs: Any) -> T:
            try:
                return fn(*args, **kwargs)
            except (*USER_ERRORS, OmegaConfBaseException, HydraException) as err:
                if os.environ.get("HYDRA_FULL_ERROR") == "1":
                    raise
                print(f"{prog}: error: {err}", file=sys.stderr)
                raise SystemExit(2) from err

        return inner

    return wrap
