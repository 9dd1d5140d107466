"""``romni-train``: fit RomniStereo, then test it on every configured test set.

Everything of a run (resolved config, checkpoints, logs, ``metrics.json``) stays in its run folder, whose path is
printed at the end. ``resume=RUN_DIR_OR_CKPT`` continues a killed run in its own folder.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import hydra
import lightning as L
import yaml
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from romnistereo import __version__
from romnistereo.apps.common import (
    RunFolderError,
    config_path,
    register_resolvers,
    resolve_checkpoint,
    resolve_init_source,
)
from romnistereo.apps.console import metrics_table
from romnistereo.training.checkpoint_io import AtomicCheckpointIO
from romnistereo.training.lineage import RUN_CONFIG, init_from
from romnistereo.training.module import RomniStereoModule

METRICS_FILE = "metrics.json"
TIMING_FILE = "timing.json"
BASELINE_FILE = "baseline_metrics.json"


def _is_child_process() -> bool:
    # Lightning's DDP launcher re-runs this script for ranks > 0 with LOCAL_RANK set.
    return int(os.environ.get("LOCAL_RANK", "0")) > 0 or int(os.environ.get("NODE_RANK", "0")) > 0


def check_multirun_strategy(cfg: DictConfig) -> None:
    """Refuse a Hydra multirun whose jobs would each launch multi-process DDP with the basic launcher.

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
    if multi and "BasicLauncher" in launcher:
        raise RunFolderError(
            "a Hydra multirun (-m) with a multi-process DDP trainer (trainer.devices="
            f"{devices}) would re-launch the whole sweep from every rank. Run the sweep's jobs with one process "
            "each (trainer=cpu / trainer=gpu), or use the submitit launcher (hydra/launcher=submitit_slurm), "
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


def save_run_config(cfg: DictConfig, run_dir: Path, lineage: dict[str, Any] | None) -> None:
    """The resolved config (with lineage) as ``<run>/config.yaml``; a resumed run keeps the first one."""
    path = run_dir / RUN_CONFIG
    if path.exists():
        return
    doc = OmegaConf.to_container(cfg, resolve=True)
    assert isinstance(doc, dict)
    doc["code"] = code_version()  # lets romni-report flag runs of one table made by different code
    if lineage is not None:
        doc["lineage"] = lineage
    run_dir.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".yaml.tmp")
    tmp.write_text(yaml.safe_dump(doc, sort_keys=False))
    os.replace(tmp, path)


def build_trainer(cfg: DictConfig, extra_callbacks: list[Any] | None = None) -> L.Trainer:
    loggers = [instantiate(v) for v in (cfg.get("logger") or {}).values() if v is not None]
    callbacks = [instantiate(v) for v in (cfg.get("callbacks") or {}).values() if v is not None]
    callbacks += list(extra_callbacks or [])
    return instantiate(cfg.trainer, logger=loggers or False, callbacks=callbacks, plugins=[AtomicCheckpointIO()])


def run(cfg: DictConfig) -> Path:
    """Fit, test, write ``metrics.json``; return the run folder."""
    failed = True
    try:
        run_dir = _run(cfg)
        failed = False
        return run_dir
    finally:
        # A wandb run left open is re-used by the next job of a Hydra multirun (Lightning's WandbLogger takes
        # over wandb.run): close it so that every job logs into its own run.
        if "wandb" in sys.modules and sys.modules["wandb"].run is not None:
            sys.modules["wandb"].finish(exit_code=1 if failed else 0)


def _run(cfg: DictConfig) -> Path:
    check_multirun_strategy(cfg)
    run_dir = Path(cfg.paths.run_dir)
    resume_ckpt = resolve_checkpoint(cfg.resume) if cfg.get("resume") else None
    _guard_run_dir(run_dir, resume_ckpt is not None, bool(cfg.get("overwrite")))
    L.seed_everything(cfg.seed, workers=True)

    datamodule = instantiate(cfg.data)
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
        save_run_config(cfg, run_dir, lineage)
        if lineage is not None:
            for logger in trainer.loggers:
                logger.log_hyperparams({"lineage/parent_checkpoint": lineage["parent_checkpoint"],
                                        "lineage/parent_sha256": lineage["parent_sha256"]})

    trainer.fit(module, datamodule=datamodule, ckpt_path=str(resume_ckpt) if resume_ckpt else None)
    if trainer.is_global_zero:
        # The accelerations training ran with (the test's timing below adds its own numbers to the same record).
        (run_dir / TIMING_FILE).write_text(json.dumps({"backend": module.backend,
                                                       "accelerations": module.accelerations}, indent=2))

    if cfg.get("test", True) and datamodule.test_names:
        trainer.test(module, datamodule=datamodule)
        results = getattr(module, "test_results", {})
        if trainer.is_global_zero:
            (run_dir / METRICS_FILE).write_text(json.dumps(results, indent=2))
            (run_dir / TIMING_FILE).write_text(json.dumps(getattr(module, "test_timing", {}), indent=2))
            print(metrics_table(results, title=f"test metrics ({cfg.task_name}), % of N"))
            baseline = getattr(module, "test_baseline_results", {})
            if baseline:
                print(metrics_table(baseline, title="constant predictor (each frame's median GT), for reference"))
                (run_dir / BASELINE_FILE).write_text(json.dumps(baseline, indent=2))
    if trainer.is_global_zero:
        print(f"run folder: {run_dir}")
    return run_dir


def main() -> None:
    """Console entry point (``romni-train``)."""
    register_resolvers()
    hydra.main(version_base="1.3", config_path=config_path(), config_name="train")(run)()


if __name__ == "__main__":
    main()
