"""What the Hydra apps share: where the configs are, run-folder resolvers, checkpoint lookup."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from omegaconf import OmegaConf

CONF_ENV = "ROMNI_CONF_DIR"


class RunFolderError(FileNotFoundError):
    """A run folder or checkpoint that cannot be used as asked; the message names it and what to do."""


def conf_dir() -> Path:
    """The Hydra config folder: ``$ROMNI_CONF_DIR``, else ``conf/`` of the source checkout this package runs from."""
    if os.environ.get(CONF_ENV):
        path = Path(os.environ[CONF_ENV])
    else:
        path = Path(__file__).resolve().parents[3] / "conf"
    if not (path / "train.yaml").is_file():
        raise RunFolderError(
            f"{path}: no Hydra configs (train.yaml) here; install the package editable from its checkout "
            f"(pip install -e .) or point {CONF_ENV} at the project's conf/ folder"
        )
    return path


def resolve_checkpoint(path: str | os.PathLike, prefer: tuple[str, ...] = ("last.ckpt",)) -> Path:
    """A checkpoint file from a checkpoint path or a run folder (``<run>/checkpoints/last.ckpt``).

    Raises:
        RunFolderError: nothing usable there (never a silent fresh start).
    """
    p = Path(path).expanduser()
    if p.is_file():
        return p.resolve()
    if p.is_dir():
        for folder in (p / "checkpoints", p):
            for name in prefer:
                if (folder / name).is_file():
                    return (folder / name).resolve()
        raise RunFolderError(f"{p}: no checkpoint found (looked for checkpoints/{prefer[0]}); nothing to resume from")
    raise RunFolderError(f"{p}: no such run folder or checkpoint file")


def latest_finished_run(runs_dir: str | os.PathLike, task_name: str) -> Path:
    """The newest run folder of ``task_name`` under ``runs_dir`` that finished (has metrics.json and last.ckpt).

    Sweeps use it so that a finetune job finds its pretrain parent without hand-editing (``latest:<task_name>``).
    """
    base = Path(runs_dir).expanduser() / task_name
    candidates = [p.parent.parent for p in base.glob("**/checkpoints/last.ckpt") if (p.parent.parent / "metrics.json").is_file()]
    if not candidates:
        raise RunFolderError(
            f"{base}: no finished '{task_name}' run (a folder with checkpoints/last.ckpt and metrics.json); "
            f"run that stage first or pass init_from=<checkpoint or run folder>"
        )
    return max(candidates, key=lambda p: (p / "metrics.json").stat().st_mtime)


def resolve_init_source(source: str, runs_dir: str | os.PathLike) -> Path:
    """``latest:<task>`` -> that task's newest finished run folder; anything else is a path."""
    if str(source).startswith("latest:"):
        return latest_finished_run(runs_dir, str(source).split(":", 1)[1])
    return Path(str(source)).expanduser()


def run_dir_of(path: str | os.PathLike) -> Path:
    """The run folder of a run folder or of a checkpoint inside ``<run>/checkpoints/``."""
    p = Path(path).expanduser().resolve()
    if p.is_file():
        return p.parent.parent if p.parent.name == "checkpoints" else p.parent
    return p


def _run_dir_resolver(resume: object, default: str) -> str:
    if resume in (None, "", "None", "null"):
        return default
    resolve_checkpoint(str(resume))  # fail early and clearly when there is nothing to resume
    return str(run_dir_of(str(resume)))


def _hydra_subdir_resolver(resume: object) -> str:
    # A resumed run keeps its first .hydra/ and records the resume's config beside it.
    if resume in (None, "", "None", "null"):
        return ".hydra"
    from datetime import datetime

    return f".hydra/resume_{datetime.now():%Y-%m-%d_%H-%M-%S}_{os.getpid()}"


def _log_version_resolver(resume: object) -> str:
    # A resumed run logs into a new sub-folder: CSVLogger would otherwise truncate the first part's metrics.csv.
    if resume in (None, "", "None", "null"):
        return ""
    from datetime import datetime

    return f"resume_{datetime.now():%Y-%m-%d_%H-%M-%S}"


def _wandb_offline_resolver() -> bool:
    # WANDB_MODE unset means offline; WANDB_MODE=online is the explicit opt-in to upload.
    return os.environ.get("WANDB_MODE", "offline") != "online"


def register_resolvers() -> None:
    """Register the ``romni_*`` OmegaConf resolvers the configs use (idempotent)."""
    resolvers: dict[str, Callable[..., object]] = {
        "romni_run_dir": _run_dir_resolver,
        "romni_hydra_subdir": _hydra_subdir_resolver,
        "romni_uid": lambda: str(os.getpid()),
        "romni_log_version": _log_version_resolver,
        "romni_wandb_offline": _wandb_offline_resolver,
    }
    for name, fn in resolvers.items():
        if not OmegaConf.has_resolver(name):
            OmegaConf.register_new_resolver(name, fn, use_cache=True)
