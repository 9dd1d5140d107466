"""``romni-train``: fit RomniStereo, then test it on every configured test set (:mod:`romnistereo.training.run`).

Everything of a run (resolved config, checkpoints, logs, ``metrics.json``) stays in its run folder, whose path is
printed at the end. ``resume=RUN_DIR_OR_CKPT`` continues a killed run in its own folder from its newest checkpoint. Under SLURM the run
folder is named by the job (``slurm_<job id>``) and a requeued job resumes there by itself. Bad input (a key, a file,
a folder) is reported in a line naming it, with exit status 2; ``HYDRA_FULL_ERROR=1`` shows the traceback.
"""

from __future__ import annotations

import contextlib
import shutil
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.errors import HydraException
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from romnistereo.apps.common import USER_ERRORS, config_path, register_launchers, register_resolvers, report_errors
from romnistereo.training.lineage import newest_checkpoint, run_dir_of
from romnistereo.training.liveness import LOCK_FILE, record_failure
from romnistereo.training.resume import resume_arguments
from romnistereo.training.run import Launch, is_child_process, train

_UNSET = ("", "null", "None")


def hydra_launch() -> Launch:
    """What Hydra says of the running job: its group choices, overrides, and whether it is one of a multirun."""
    try:
        hc = HydraConfig.get()
    except ValueError:  # composed without @hydra.main (tests, notebooks)
        return Launch()
    return Launch(choices=dict(hc.runtime.choices), overrides=tuple(hc.overrides.task),
                  multirun=hc.mode == RunMode.MULTIRUN,
                  launcher=str(OmegaConf.select(hc, "launcher._target_", default="") or ""))


def _hydra_files_only(run_dir: Path) -> bool:
    """Whether ``run_dir`` holds nothing but what Hydra writes into a new job's folder (``.hydra/``, the log)."""
    return run_dir.is_dir() and all(p.name in (".hydra", LOCK_FILE) or p.suffix == ".log" for p in run_dir.iterdir())


def _remove_hydra_files(run_dir: Path) -> None:
    shutil.rmtree(run_dir / ".hydra", ignore_errors=True)
    for log_file in [*run_dir.glob("*.log"), run_dir / LOCK_FILE]:
        log_file.unlink(missing_ok=True)
    with contextlib.suppress(OSError):
        run_dir.rmdir()


def task(cfg: DictConfig) -> float | None:
    """The Hydra task: train (:func:`romnistereo.training.run.train`); the objective for optimising sweepers."""
    run_dir = Path(cfg.paths.run_dir)
    # A run refused for its input leaves no run folder behind (Hydra made one for the job before it started).
    new_folder = not cfg.get("resume") and _hydra_files_only(run_dir)
    try:
        return train(cfg, hydra_launch())[1]
    except (*USER_ERRORS, OmegaConfBaseException, HydraException):
        if new_folder and _hydra_files_only(run_dir) and not is_child_process():
            _remove_hydra_files(run_dir)
        raise
    except Exception as err:
        # The run itself failed (not its input): its folder says so and why (a killed run writes nothing).
        if not is_child_process() and run_dir.is_dir():
            record_failure(run_dir, err)
        raise


def resume_argument(argv: list[str]) -> str | None:
    """The run that ``resume=`` names on a single run's command line (None for none or a multirun), checked to
    hold a checkpoint before Hydra resolves the run folder from it (where the error would be Hydra's traceback).

    Raises:
        RunFolderError: a ``resume=`` (of a single value; each job of a sweep over several checks its own) with
            nothing to resume.
    """
    values = [a.split("=", 1)[1] for a in argv if a.startswith("resume=")]
    for value in values:
        if value not in _UNSET and "," not in value:
            newest_checkpoint(value)
    if not values or values[-1] in _UNSET or "-m" in argv or "--multirun" in argv:
        return None
    return values[-1]


def main() -> None:
    """Console entry point (``romni-train``)."""
    register_resolvers()
    register_launchers()
    resume = report_errors("romni-train")(resume_argument)(sys.argv[1:])
    if resume is not None:
        # The run's own command line, then the user's (see romnistereo.training.resume).
        sys.argv[1:] = report_errors("romni-train")(resume_arguments)(sys.argv[1:], run_dir_of(resume))
    app = hydra.main(version_base="1.3", config_path=config_path(), config_name="train")
    app(report_errors("romni-train")(task))()


if __name__ == "__main__":
    main()
