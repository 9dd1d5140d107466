"""``romni-train``: fit RomniStereo, then test it on every configured test set.

Everything of a run (resolved config, checkpoints, logs, ``metrics.json``) stays in its run folder, whose path is
printed at the end. ``resume=RUN_DIR_OR_CKPT`` continues a killed run in its own folder from its newest checkpoint. Under SLURM the run
folder is named by the job (``slurm_<job id>``) and a requeued job resumes there by itself. Bad input (a key, a file,
a folder) is reported in a line naming it, with exit status 2; ``HYDRA_FULL_ERROR=1`` shows the traceback.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import hydra
import lightning as L
import torch
import yaml
from hydra.core.hydra_config import HydraConfig
from hydra.errors import HydraException, InstantiationException
from hydra.types import RunMode
from hydra.utils import instantiate
from lightning.pytorch.plugins.environments import SLURMEnvironment
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from romnistereo import __version__
from romnistereo.accel import BACKENDS
from romnistereo.apps.common import (
    RunFolderError,
    config_path,
    register_launchers,
    register_resolvers,
    resolve_checkpoint,
    resolve_init_source,
    slurm_job_tag,
    slurm_restart_count,
)
from romnistereo.apps.console import metrics_table
from romnistereo.apps.inference import USER_ERRORS, report_errors
from romnistereo.atomic import write_text
from romnistereo.geometry import ConfigError
from romnistereo.training.callbacks import JobRequeued, RequeueOnSignal
from romnistereo.training.checkpoint_io import AtomicCheckpointIO
from romnistereo.training.lineage import RUN_CONFIG, checkpoint_step, init_from, newest_checkpoint, run_dir_of
from romnistereo.training.liveness import LOCK_FILE, record_failure, run_lock
from romnistereo.training.module import RomniStereoModule, check_module_config
from romnistereo.training.precision import apply_precision, precision_plugin
from romnistereo.training.recipe import recipe_record
from romnistereo.training.resume import check_resume_config, record_resume, resume_arguments
from romnistereo.training.variants import recorded_variant

METRICS_FILE = "metrics.json"
TIMING_FILE = "timing.json"
BASELINE_FILE = "baseline_metrics.json"


class TrainConfigError(ConfigError):
    """A ``romni-train`` setting that cannot work; the message names the key and what to set."""


#: Trainer keys that must be whole numbers (a typo such as ``trainer.max_steps=abc`` fails here, by name).
_INT_TRAINER_KEYS = ("max_epochs", "max_steps", "num_nodes", "log_every_n_steps", "check_val_every_n_epoch",
                     "accumulate_grad_batches", "num_sanity_val_steps")


def _hydra_choice(group: str) -> str | None:
    try:
        return HydraConfig.get().runtime.choices.get(group)
    except ValueError:  # composed without @hydra.main (tests, notebooks)
        return None


def _task_overrides() -> list[str]:
    try:
        return list(HydraConfig.get().overrides.task)
    except ValueError:
        return []


def validate_config(cfg: DictConfig) -> None:
    """Refuse, by key, settings that would fail later with a traceback; set the precision keys (``precision``).

    Raises:
        TrainConfigError: a wrong type, an unknown backend, a GPU trainer without a GPU.
        PrecisionError: see :func:`romnistereo.training.precision.apply_precision`.
    """
    for key in _INT_TRAINER_KEYS:
        value = cfg.trainer.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int)):
            raise TrainConfigError(f"trainer.{key}={value!r}: expected a whole number (or null)")
    every = cfg.get("checkpoint_every_n_steps")
    if every is not None and (isinstance(every, bool) or not isinstance(every, int) or every < 0):
        raise TrainConfigError(f"checkpoint_every_n_steps={every!r}: expected a whole number >= 0 (0: epoch ends only)")
    backend = str(OmegaConf.select(cfg, "model.backend", default="auto"))
    if backend not in BACKENDS:
        raise TrainConfigError(f"model.backend={backend}: expected one of {', '.join(BACKENDS)}")
    accelerator = str(cfg.trainer.get("accelerator", "auto"))
    if accelerator in ("gpu", "cuda") and not torch.cuda.is_available():
        experiment, trainer = _hydra_choice("experiment"), _hydra_choice("trainer")
        chosen = f"trainer.accelerator={accelerator}"
        if trainer:
            by_user = any(o.split("=", 1)[0].lstrip("+~") == "trainer" for o in _task_overrides())
            chosen = f"trainer={trainer}" if by_user else f"experiment={experiment} chose trainer={trainer}"
        fp16 = " precision=fp32" if str(cfg.get("precision")) == "fp16-mixed" else ""  # fp16-mixed is CUDA only
        raise TrainConfigError(f"{chosen}, but this machine has no CUDA GPU (torch.cuda.is_available() is False); "
                               f"override trainer=cpu{fp16} to run it on the CPU")
    check_module_config(cfg.module)
    apply_precision(cfg)


def _is_child_process() -> bool:
    # Lightning's DDP launcher re-runs this script for ranks > 0 with LOCAL_RANK set.
    return int(os.environ.get("LOCAL_RANK", "0")) > 0 or int(os.environ.get("NODE_RANK", "0")) > 0


def check_multirun_strategy(cfg: DictConfig) -> None:
    """Refuse a Hydra multirun whose jobs would each launch multi-process DDP with a local launcher (basic, joblib).

    Lightning re-executes ``sys.argv`` for the extra ranks, which under ``-m`` re-launches the whole sweep
    (a known Lightning + Hydra fault): stop at once instead of hanging.
    """
    try:
        hc = HydraConfig.get()
    except ValueError:
        return
    if hc.mode != RunMode.MULTIRUN:
        return
    launcher = str(OmegaConf.select(hc, "launcher._target_", default="") or "")
    devices = cfg.trainer.get("devices", 1)
    multi = (isinstance(devices, int) and (devices > 1 or devices == -1)) or (
        isinstance(devices, (list, str)) and str(devices) not in ("1", "auto")
    ) or int(cfg.trainer.get("num_nodes", 1)) > 1
    if multi and ("BasicLauncher" in launcher or "JoblibLauncher" in launcher):
        raise RunFolderError(
            "a Hydra multirun (-m) with a multi-process DDP trainer (trainer.devices="
            f"{devices}) would re-launch the whole sweep from every rank. Run the sweep's jobs with one process "
            "each (trainer=cpu / trainer=gpu), or use the submitit launcher (hydra/launcher=slurm), "
            "which starts every job's processes itself"
        )


def _guard_run_dir(run_dir: Path, resuming: bool, overwrite: bool) -> None:
    if resuming or overwrite or _is_child_process():
        return
    existing = [p for p in (run_dir / "checkpoints", run_dir / METRICS_FILE) if p.exists()]
    if existing:
        raise RunFolderError(
            f"{run_dir} already holds results ({', '.join(p.name for p in existing)}); pick another run folder, "
            "resume it with resume=<run folder>, or pass overwrite=true to replace them"
        )


def code_version() -> dict[str, Any]:
    """``romnistereo.__version__`` and, when the package runs from a git checkout, its commit and dirty flag."""
    info: dict[str, Any] = {"version": __version__, "git_commit": None, "git_dirty": None}
    src = Path(__file__).resolve().parent
    # --no-optional-locks: never touch the index of a checkout that others may be committing in.
    git = ["git", "--no-optional-locks", "-C", str(src)]
    try:
        commit = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        if commit.returncode == 0:
            info["git_commit"] = commit.stdout.strip()
            status = subprocess.run([*git, "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                                    text=True, timeout=5)
            info["git_dirty"] = bool(status.stdout.strip()) if status.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        pass  # no git here (an installed wheel): the version alone
    return info


def save_run_config(cfg: DictConfig, run_dir: Path, lineage: dict[str, Any] | None,
                    recipe: dict[str, Any] | None = None) -> None:
    """The resolved config (with lineage and the recipe record, see :mod:`romnistereo.training.recipe`) as
    ``<run>/config.yaml``; a resumed run keeps the first one."""
    path = run_dir / RUN_CONFIG
    if path.exists():
        return
    doc = OmegaConf.to_container(cfg, resolve=True)
    assert isinstance(doc, dict)
    doc["code"] = code_version()  # lets romni-report flag runs of one table made by different code
    doc.update(recorded_variant(doc.get("model") or {}, doc.get("variant")))  # from the model, not the key
    if recipe is not None:
        doc["recipe"] = recipe
    if lineage is not None:
        doc["lineage"] = lineage
    write_text(path, yaml.safe_dump(doc, sort_keys=False))


def _instantiate_logger(key: str, node: DictConfig) -> Any:
    """``logger.<key>``; a logger whose package is missing is a one-line error naming the extra that installs it."""
    try:
        return instantiate(node)
    except InstantiationException as err:
        missing = err.__cause__ if isinstance(err.__cause__, ImportError) else None
        if missing is None:
            raise
        extras = importlib.metadata.metadata("romnistereo").get_all("Provides-Extra") or []
        fix = f"pip install -e '.[{key}]'" if key in extras else "install the package it names"
        raise TrainConfigError(f"logger.{key} ({node.get('_target_')}) needs a package that is not installed "
                               f"({' '.join(str(missing).split())}): {fix}, or choose another logger=") from err


def build_trainer(cfg: DictConfig, extra_callbacks: list[Any] | None = None) -> L.Trainer:
    """The trainer of ``cfg.trainer`` with the run's loggers, callbacks and plugins: atomic checkpoint writes, the
    precision plugin of a mixed ``trainer.precision`` (:mod:`romnistereo.training.precision`) and, in a SLURM
    batch task, Lightning's ``SLURMEnvironment`` plus, with ``cluster.auto_requeue``, :class:`RequeueOnSignal` on
    ``cluster.requeue_signal``: it saves ``checkpoints/requeue.ckpt`` at a batch end and requeues the job."""
    loggers = [_instantiate_logger(key, v) for key, v in (cfg.get("logger") or {}).items() if v is not None]
    callbacks = [instantiate(v) for v in (cfg.get("callbacks") or {}).values() if v is not None]
    callbacks += list(extra_callbacks or [])
    plugins: list[Any] = [AtomicCheckpointIO()]
    overrides: dict[str, Any] = {}
    mixed = precision_plugin(str(cfg.trainer.get("precision", "32-true")), str(cfg.trainer.get("accelerator", "cpu")))
    if mixed is not None:
        plugins.append(mixed)
        overrides["precision"] = None  # the plugin carries it (Lightning takes one or the other)
    if slurm_job_tag() is not None:
        cluster = cfg.get("cluster") or {}
        requeue = str(cluster.get("requeue_signal", "SIGUSR1"))
        if requeue not in signal.Signals.__members__:
            raise TrainConfigError(f"cluster.requeue_signal={requeue}: expected a signal name such as SIGUSR1")
        # Lightning's SLURM environment (ranks, addresses) without its own requeue handler: RequeueOnSignal saves
        # at a batch end instead of mid-step.
        plugins.append(SLURMEnvironment(auto_requeue=False))
        if bool(cluster.get("auto_requeue", True)):
            callbacks.append(RequeueOnSignal(signal.Signals[requeue]))
    return instantiate(cfg.trainer, logger=loggers or False, callbacks=callbacks, plugins=plugins, **overrides)


def _resume_checkpoint(cfg: DictConfig, run_dir: Path) -> Path | None:
    """What this run resumes from: ``resume=`` (its newest checkpoint), or, for a SLURM job that was restarted or
    whose own folder holds checkpoints already, the newest checkpoint of that folder; None for a fresh start."""
    if cfg.get("resume"):
        return newest_checkpoint(cfg.resume)
    tag = slurm_job_tag()
    if tag is None or not (slurm_restart_count() > 0 or run_dir.name == tag):
        return None
    try:
        return newest_checkpoint(run_dir)
    except RunFolderError:
        return None  # requeued before its first save: a fresh start in the same folder


def run(cfg: DictConfig) -> Path:
    """Fit, test, write ``metrics.json``; return the run folder."""
    return _run_and_close(cfg)[0]


def optimize(cfg: DictConfig) -> float | None:
    """Fit and test as :func:`run`; return the configured ``objective`` for Hydra's optimising sweepers."""
    return _run_and_close(cfg)[1]


def _objective(cfg: DictConfig, scalars: dict[str, float]) -> float | None:
    name = cfg.get("objective")
    if name is None:
        return None
    if str(name) not in scalars:
        raise TrainConfigError(f"objective={name}: this run logged no such metric; it logged "
                               f"{', '.join(sorted(scalars)) or 'none'} (validation needs data.max_val_frames > 0, "
                               "test metrics test=true)")
    return scalars[str(name)]


def _hydra_files_only(run_dir: Path) -> bool:
    """Whether ``run_dir`` holds nothing but what Hydra writes into a new job's folder (``.hydra/``, the log)."""
    return run_dir.is_dir() and all(p.name in (".hydra", LOCK_FILE) or p.suffix == ".log" for p in run_dir.iterdir())


def _remove_hydra_files(run_dir: Path) -> None:
    shutil.rmtree(run_dir / ".hydra", ignore_errors=True)
    for log_file in [*run_dir.glob("*.log"), run_dir / LOCK_FILE]:
        log_file.unlink(missing_ok=True)
    with contextlib.suppress(OSError):
        run_dir.rmdir()


def _run_and_close(cfg: DictConfig) -> tuple[Path, float | None]:
    failed, requeued = True, False
    run_dir = Path(cfg.paths.run_dir)
    # A run refused for its input leaves no run folder behind (Hydra made one for the job before it started).
    new_folder = not cfg.get("resume") and _hydra_files_only(run_dir)
    # Rank 0 holds the run's lock while it trains (romni-study tells a running run from a killed one by it).
    lock = contextlib.nullcontext() if _is_child_process() else run_lock(run_dir)
    try:
        with lock:
            run_dir, scalars = _run(cfg)
            value = _objective(cfg, scalars)
        failed = False
        return run_dir, value
    except (*USER_ERRORS, OmegaConfBaseException, HydraException):
        if new_folder and _hydra_files_only(run_dir) and not _is_child_process():
            _remove_hydra_files(run_dir)
        raise
    except JobRequeued:
        # SLURM's SIGTERM of the requeue may already have stopped the wandb service: leave wandb alone, so that the
        # process ends with this exit and not with a connection error (the requeued job logs on).
        requeued = True
        raise
    except Exception as err:
        # The run itself failed (not its input): its folder says so and why (a killed run writes nothing).
        if not _is_child_process() and run_dir.is_dir():
            record_failure(run_dir, err)
        raise
    finally:
        # A wandb run left open is re-used by the next job of a Hydra multirun (Lightning's WandbLogger takes
        # over wandb.run): close it so that every job logs into its own run.
        if not requeued and "wandb" in sys.modules and sys.modules["wandb"].run is not None:
            sys.modules["wandb"].finish(exit_code=1 if failed else 0)


def _run(cfg: DictConfig) -> tuple[Path, dict[str, float]]:
    """Fit and test; the run folder and the run's last scalar metrics (``val/...`` at the last validation,
    ``test/<set>/<metric>``)."""
    check_multirun_strategy(cfg)
    validate_config(cfg)
    run_dir = Path(cfg.paths.run_dir)
    resume_ckpt = _resume_checkpoint(cfg, run_dir)
    _guard_run_dir(run_dir, resume_ckpt is not None, bool(cfg.get("overwrite")))
    resumed_changes: dict[str, tuple[Any, Any]] | None = None
    if resume_ckpt is not None and not _is_child_process():
        resumed_changes = check_resume_config(run_dir, OmegaConf.to_container(cfg, resolve=True),
                                              "resume" if cfg.get("resume") else "requeue")
    if cfg.get("init_from") and resume_ckpt is None:
        # Before the data is loaded: a wrong path fails in a second, not after minutes of rendering.
        resolve_checkpoint(resolve_init_source(cfg.init_from, cfg.paths.runs_dir))
    datamodule = instantiate(cfg.data)
    datamodule.check_sources()
    L.seed_everything(cfg.seed, workers=True)
    data_spec = {"equirect_size": list(datamodule.equirect_size), "num_invdepth": datamodule.num_invdepth,
                 "phi_deg": datamodule.phi_deg, "use_rgb": datamodule.use_rgb}
    module = RomniStereoModule(net=cfg.model, data_spec=data_spec, **cfg.module)
    lineage = None
    if cfg.get("init_from") and resume_ckpt is None:
        lineage = init_from(module.net, resolve_init_source(cfg.init_from, cfg.paths.runs_dir))
    elif resume_ckpt is not None and (run_dir / RUN_CONFIG).is_file():
        lineage = (yaml.safe_load((run_dir / RUN_CONFIG).read_text()) or {}).get("lineage")
    trainer = build_trainer(cfg)
    if trainer.is_global_zero:
        save_run_config(cfg, run_dir, lineage,
                        recipe_record(cfg, datamodule, _hydra_choice("experiment"), world_size=trainer.world_size))
        if resume_ckpt is not None and resumed_changes is not None:
            how = "resume" if cfg.get("resume") else "requeue"
            extra = {"slurm_restart": slurm_restart_count()} if how == "requeue" else {}
            record_resume(run_dir, resume_ckpt, checkpoint_step(resume_ckpt), resumed_changes, how,
                          {**extra, "code": code_version()})
        if lineage is not None:
            for logger in trainer.loggers:
                logger.log_hyperparams({"lineage/parent_checkpoint": lineage["parent_checkpoint"],
                                        "lineage/parent_sha256": lineage["parent_sha256"]})

    trainer.fit(module, datamodule=datamodule, ckpt_path=str(resume_ckpt) if resume_ckpt else None)
    scalars = {k: float(v) for k, v in trainer.callback_metrics.items() if v.numel() == 1}
    if trainer.is_global_zero:
        # The accelerations training ran with (the test's timing below adds its own numbers to the same record).
        write_text(run_dir / TIMING_FILE, json.dumps({"backend": module.backend,
                                                     "accelerations": module.accelerations,
                                                     "accelerations_skipped": module.accelerations_skipped,
                                                     "threads": torch.get_num_threads()}, indent=2))

    if cfg.get("test", True) and datamodule.test_names:
        trainer.test(module, datamodule=datamodule)
        results = getattr(module, "test_results", {})
        scalars.update({f"test/{name}/{k}": float(v) for name, values in results.items() for k, v in values.items()})
        if trainer.is_global_zero:
            write_text(run_dir / METRICS_FILE, json.dumps(results, indent=2))
            write_text(run_dir / TIMING_FILE, json.dumps(getattr(module, "test_timing", {}), indent=2))
            print(metrics_table(results, title=f"test metrics ({cfg.task_name}), % of N"))
            baseline = getattr(module, "test_baseline_results", {})
            if baseline:
                print(metrics_table(baseline, title="constant predictor (each frame's median GT), for reference"))
                write_text(run_dir / BASELINE_FILE, json.dumps(baseline, indent=2))
    if trainer.is_global_zero:
        print(f"run folder: {run_dir}")
    return run_dir, scalars


def _check_resume_argument(argv: list[str]) -> None:
    """Fail on a ``resume=`` with nothing to resume before Hydra resolves the run folder from it (where the
    error would surface as Hydra's traceback)."""
    for arg in argv:
        if arg.startswith("resume=") and arg.split("=", 1)[1] not in ("", "null", "None"):
            value = arg.split("=", 1)[1]
            if "," not in value:  # a sweep over several values: each job checks its own
                newest_checkpoint(value)


def _single_resume(argv: list[str]) -> str | None:
    """The run that ``resume=`` names on a single run's command line (None for none or a multirun)."""
    if "-m" in argv or "--multirun" in argv:
        return None
    values = [a.split("=", 1)[1] for a in argv if a.startswith("resume=")]
    return values[-1] if values and values[-1] not in ("", "null", "None") else None


def main() -> None:
    """Console entry point (``romni-train``)."""
    register_resolvers()
    register_launchers()
    task = report_errors("romni-train")(optimize)
    report_errors("romni-train")(_check_resume_argument)(sys.argv[1:])
    resume = _single_resume(sys.argv[1:])
    if resume is not None:
        # The run's own command line, then the user's (see romnistereo.training.resume).
        sys.argv[1:] = report_errors("romni-train")(resume_arguments)(sys.argv[1:], run_dir_of(resume))
    hydra.main(version_base="1.3", config_path=config_path(), config_name="train")(task)()


if __name__ == "__main__":
    main()
