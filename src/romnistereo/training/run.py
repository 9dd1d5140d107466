"""One training run of a composed ``romni-train`` config: check it, fit, test, and write the run folder.

Everything of a run stays in its folder (``paths.run_dir``): the resolved config with its code, recipe, lineage and
resume records (``config.yaml``), checkpoints, logs, ``metrics.json``, ``timing.json`` and, beside the test
metrics, the constant predictor's (``baseline_metrics.json``). What the launcher knows of the job beyond its config
(the config-group choices, the command-line overrides, a multirun) comes in as a :class:`Launch`, so that nothing
here depends on a running Hydra application.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import json
import os
import signal
import subprocess
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lightning as L
import torch
import yaml
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from lightning.pytorch.plugins.environments import SLURMEnvironment
from omegaconf import DictConfig, OmegaConf

from romnistereo import __version__
from romnistereo.accel import BACKENDS
from romnistereo.atomic import write_text
from romnistereo.geometry import ConfigError
from romnistereo.metrics import metrics_table
from romnistereo.training.callbacks import JobRequeued, RequeueOnSignal
from romnistereo.training.checkpoint_io import AtomicCheckpointIO
from romnistereo.training.lineage import (
    RUN_CONFIG,
    RunFolderError,
    checkpoint_step,
    init_from,
    newest_checkpoint,
    resolve_checkpoint,
    resolve_init_source,
)
from romnistereo.training.liveness import run_lock
from romnistereo.training.module import RomniStereoModule, check_module_config
from romnistereo.training.precision import apply_precision, precision_plugin
from romnistereo.training.recipe import recipe_record
from romnistereo.training.resume import check_resume_config, record_resume
from romnistereo.training.slurm import slurm_job_tag, slurm_restart_count
from romnistereo.training.variants import recorded_variant

METRICS_FILE = "metrics.json"
TIMING_FILE = "timing.json"
BASELINE_FILE = "baseline_metrics.json"


class TrainConfigError(ConfigError):
    """A ``romni-train`` setting that cannot work; the message names the key and what to set."""


#: Trainer keys that must be whole numbers (a typo such as ``trainer.max_steps=abc`` fails here, by name).
_INT_TRAINER_KEYS = ("max_epochs", "max_steps", "num_nodes", "log_every_n_steps", "check_val_every_n_epoch",
                     "accumulate_grad_batches", "num_sanity_val_steps")


@dataclass(frozen=True)
class Launch:
    """What the launcher says of a job beyond its config (the defaults: a config composed without a launcher).

    Attributes:
        choices: the config-group choices (``experiment``, ``trainer``, ...), as Hydra's ``runtime.choices``.
        overrides: the job's command-line overrides (``key=value``).
        multirun: the job is one of a multirun (``-m``).
        launcher: the multirun launcher's ``_target_`` ('' for none).
    """

    choices: Mapping[str, str | None] = field(default_factory=dict)
    overrides: tuple[str, ...] = ()
    multirun: bool = False
    launcher: str = ""


def is_child_process() -> bool:
    """Whether this process is an extra rank that Lightning's DDP launcher started (``LOCAL_RANK`` or
    ``NODE_RANK`` > 0): it re-runs the command of rank zero, which alone writes the run's records."""
    return int(os.environ.get("LOCAL_RANK", "0")) > 0 or int(os.environ.get("NODE_RANK", "0")) > 0


def validate_config(cfg: DictConfig, launch: Launch | None = None) -> None:
    """Refuse, by key, settings that would fail later with a traceback; set the precision keys (``precision``).

    ``launch`` names, for a GPU trainer without a GPU, whether the user or the experiment chose the trainer.

    Raises:
        TrainConfigError: a wrong type, an unknown backend, a GPU trainer without a GPU.
        PrecisionError: see :func:`romnistereo.training.precision.apply_precision`.
    """
    launch = launch or Launch()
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
        experiment, trainer = launch.choices.get("experiment"), launch.choices.get("trainer")
        chosen = f"trainer.accelerator={accelerator}"
        if trainer:
            by_user = any(o.split("=", 1)[0].lstrip("+~") == "trainer" for o in launch.overrides)
            chosen = f"trainer={trainer}" if by_user else f"experiment={experiment} chose trainer={trainer}"
        fp16 = " precision=fp32" if str(cfg.get("precision")) == "fp16-mixed" else ""  # fp16-mixed is CUDA only
        raise TrainConfigError(f"{chosen}, but this machine has no CUDA GPU (torch.cuda.is_available() is False); "
                               f"override trainer=cpu{fp16} to run it on the CPU")
    check_module_config(cfg.module)
    apply_precision(cfg)


def check_multirun_strategy(cfg: DictConfig, launch: Launch) -> None:
    """Refuse a multirun whose jobs would each launch multi-process DDP with a local launcher (basic, joblib).

    Lightning re-executes ``sys.argv`` for the extra ranks, which under ``-m`` re-launches the whole sweep
    (a known Lightning + Hydra fault): stop at once instead of hanging.
    """
    if not launch.multirun:
        return
    devices = cfg.trainer.get("devices", 1)
    multi = (isinstance(devices, int) and (devices > 1 or devices == -1)) or (
        isinstance(devices, (list, str)) and str(devices) not in ("1", "auto")
    ) or int(cfg.trainer.get("num_nodes", 1)) > 1
    if multi and ("BasicLauncher" in launch.launcher or "JoblibLauncher" in launch.launcher):
        raise RunFolderError(
            "a Hydra multirun (-m) with a multi-process DDP trainer (trainer.devices="
            f"{devices}) would re-launch the whole sweep from every rank. Run the sweep's jobs with one process "
            "each (trainer=cpu / trainer=gpu), or use the submitit launcher (hydra/launcher=slurm), "
            "which starts every job's processes itself"
        )


def guard_run_dir(run_dir: Path, resuming: bool, overwrite: bool) -> None:
    """Refuse a fresh run in a folder that holds results already (checkpoints, ``metrics.json``).

    Raises:
        RunFolderError: the folder holds results, and the run neither resumes nor has ``overwrite``.
    """
    if resuming or overwrite or is_child_process():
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


def instantiate_logger(key: str, node: DictConfig) -> Any:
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
    loggers = [instantiate_logger(key, v) for key, v in (cfg.get("logger") or {}).items() if v is not None]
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


def resume_checkpoint(cfg: DictConfig, run_dir: Path) -> Path | None:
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


def objective(cfg: DictConfig, scalars: Mapping[str, float]) -> float | None:
    """The value of the metric ``cfg.objective`` names among the run's last scalars (None without an objective).

    Raises:
        TrainConfigError: the run logged no such metric (the message lists those it logged).
    """
    name = cfg.get("objective")
    if name is None:
        return None
    if str(name) not in scalars:
        raise TrainConfigError(f"objective={name}: this run logged no such metric; it logged "
                               f"{', '.join(sorted(scalars)) or 'none'} (validation needs data.max_val_frames > 0, "
                               "test metrics test=true)")
    return scalars[str(name)]


def run(cfg: DictConfig, launch: Launch | None = None) -> Path:
    """Fit, test, write ``metrics.json``; return the run folder (see :func:`train`)."""
    return train(cfg, launch)[0]


def train(cfg: DictConfig, launch: Launch | None = None) -> tuple[Path, float | None]:
    """Fit and test (:func:`fit_and_test`); return the run folder and the configured ``objective``, the value
    Hydra's optimising sweepers minimise (None without one). A wandb run it opened is closed, whatever the end."""
    failed, requeued = True, False
    # Rank 0 holds the run's lock while it trains (romni-study tells a running run from a killed one by it).
    lock = contextlib.nullcontext() if is_child_process() else run_lock(Path(cfg.paths.run_dir))
    try:
        with lock:
            run_dir, scalars = fit_and_test(cfg, launch or Launch())
            value = objective(cfg, scalars)
        failed = False
        return run_dir, value
    except JobRequeued:
        # SLURM's SIGTERM of the requeue may already have stopped the wandb service: leave wandb alone, so that the
        # process ends with this exit and not with a connection error (the requeued job logs on).
        requeued = True
        raise
    finally:
        # A wandb run left open is re-used by the next job of a Hydra multirun (Lightning's WandbLogger takes
        # over wandb.run): close it so that every job logs into its own run.
        if not requeued and "wandb" in sys.modules and sys.modules["wandb"].run is not None:
            sys.modules["wandb"].finish(exit_code=1 if failed else 0)


def fit_and_test(cfg: DictConfig, launch: Launch) -> tuple[Path, dict[str, float]]:
    """Check ``cfg``, fit and test; the run folder and the run's last scalar metrics (``val/...`` at the last
    validation, ``test/<set>/<metric>``)."""
    check_multirun_strategy(cfg, launch)
    validate_config(cfg, launch)
    run_dir = Path(cfg.paths.run_dir)
    resume_ckpt = resume_checkpoint(cfg, run_dir)
    guard_run_dir(run_dir, resume_ckpt is not None, bool(cfg.get("overwrite")))
    resumed_changes: dict[str, tuple[Any, Any]] | None = None
    if resume_ckpt is not None and not is_child_process():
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
                        recipe_record(cfg, datamodule, launch.choices.get("experiment"),
                                      world_size=trainer.world_size))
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
