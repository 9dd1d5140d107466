"""Whether a run follows the paper's recipe, and each way it does not: the ``recipe`` record of its config.yaml.

The record, for the report to read::

    recipe:
      paper: false                 # true only when deviations is empty
      experiment: pretrain         # the paper stage compared with (a run of no paper experiment: its stage)
      paper_experiment: true       # the run named experiment=pretrain / finetune
      deviations: [data, epochs]   # by name, see below
      epochs: {run: 15, paper: 15, official_readme: 16}
      batch: {per_device: 1, world_size: 8, accumulate_grad_batches: 1, global: 8, paper: 1}
      batchnorm: {sync: false, frames: 1, paper: 1}   # frames per BatchNorm statistic in training
      scaling: {rule: sqrt, base_lr: 5.0e-4, lr: 1.41e-3, global_batch: 8}   # only with module.lr_scaling

Deviation names: ``experiment`` (no paper experiment was named), the datamodule's own (``recipe_deviations()``:
``data``, ``validation frames``, ``grids``; a datamodule without that method counts as ``data``), ``epochs``
(``trainer.max_epochs`` against the paper's, or a step or time limit), ``schedule`` (``module.schedule_steps``: a
one-cycle not laid out over the run), ``optimiser`` (``module.lr``, ``weight_decay``, ``eps`` or ``pct_start``
against the paper's AdamW and one-cycle: 5e-4, 1e-5, 1e-8, 1 %), ``iterations`` (``module.train_iters`` /
``eval_iters`` against 12 / 12), ``precision`` (against the official fp16 autocast with a gradient scaler,
``precision=fp16-mixed``), ``initialisation`` (``model.encoder_centred_init`` against PyTorch's default),
``batch`` (the global batch, per-device batch x world size x ``trainer.accumulate_grad_batches``, against the
official 1), ``world size`` (processes, ``trainer.devices`` x ``trainer.num_nodes`` as the trainer resolves them,
against the paper's one GPU) and ``batchnorm`` (a BatchNorm statistic in training over other than the official one
frame: a per-device batch > 1, or ``trainer.sync_batchnorm`` over several processes).

With ``module.lr_scaling`` (``sqrt`` or ``linear``) the peak rate is ``module.lr`` x sqrt(global batch) or x global
batch (:func:`scaled_lr`): ``module.lr`` is then the rate at the paper's global batch 1 and is what ``optimiser``
compares, ``scaling`` records the rule and the rate the run used, and ``batch`` is still named.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from romnistereo.training.precision import OFFICIAL_PRECISION

#: The paper's recipe per stage. The finetune's 15 epochs are the paper's; the official README says 16.
PAPER_RECIPES: dict[str, dict[str, Any]] = {
    "pretrain": {"epochs": 30, "train_iters": 12, "eval_iters": 12, "precision": OFFICIAL_PRECISION},
    "finetune": {"epochs": 15, "official_readme_epochs": 16, "train_iters": 12, "eval_iters": 12,
                 "precision": OFFICIAL_PRECISION},
}


#: The official training's batch: one frame per optimiser step on one GPU, no accumulation (the official code's
#: default batch size; the paper trains on one RTX 3090).
PAPER_BATCH = 1

#: ``module.lr_scaling`` rules: the peak rate's factor for a global batch B (the paper's rate is for B = 1).
LR_SCALING_RULES: dict[str, Callable[[int], float]] = {"sqrt": math.sqrt, "linear": float}

#: The paper's optimiser and schedule (AdamW, one-cycle peak and warm-up fraction), as the module's keys.
PAPER_OPTIMISER: dict[str, float] = {"lr": 5e-4, "weight_decay": 1e-5, "eps": 1e-8, "pct_start": 0.01}


def data_deviations(datamodule: object) -> list[str]:
    """The datamodule's ``recipe_deviations()``, or ``["data"]`` for one that has no such method."""
    fn = getattr(datamodule, "recipe_deviations", None)
    return [str(d) for d in fn()] if callable(fn) else ["data"]


def scaled_lr(lr: float, rule: str | None, global_batch: int) -> float:
    """The peak learning rate for ``global_batch`` frames per optimiser step under ``rule`` (``module.lr_scaling``:
    None keeps ``lr``, ``sqrt`` multiplies it by sqrt(global batch), ``linear`` by the global batch)."""
    if rule is None:
        return float(lr)
    if rule not in LR_SCALING_RULES:
        raise ValueError(f"module.lr_scaling={rule}: expected null, {' or '.join(LR_SCALING_RULES)}")
    return float(lr) * LR_SCALING_RULES[rule](int(global_batch))


def configured_world_size(trainer_cfg: DictConfig) -> int:
    """The processes ``trainer_cfg`` asks for (``devices`` x ``num_nodes``); ``devices: -1`` / ``auto`` on a GPU
    trainer counts this machine's CUDA devices. The trainer's own ``world_size`` is the authority when it exists."""
    devices = trainer_cfg.get("devices", 1)
    if isinstance(devices, (list, tuple)) or OmegaConf.is_list(devices):
        count = len(devices)
    elif isinstance(devices, str) and "," in devices:  # GPU indices, "0,1"
        count = len([d for d in devices.split(",") if d.strip()])
    elif str(devices) in ("-1", "auto"):
        gpu = str(trainer_cfg.get("accelerator", "cpu")) in ("gpu", "cuda", "auto")
        count = max(1, torch.cuda.device_count()) if gpu else 1
    else:
        count = int(devices)
    return count * int(trainer_cfg.get("num_nodes") or 1)


def recipe_record(cfg: DictConfig, datamodule: object, experiment: str | None,
                  world_size: int | None = None) -> dict[str, Any]:
    """The ``recipe`` record (see the module docstring) of a run of ``cfg`` on ``datamodule``.

    Args:
        experiment: the experiment the run named (Hydra's ``experiment`` choice), None when unknown.
        world_size: the processes of the run (the trainer's ``world_size``); None: :func:`configured_world_size`.
    """
    paper_experiment = experiment in PAPER_RECIPES
    stage = experiment if paper_experiment else str(cfg.get("stage") or "pretrain")
    paper = PAPER_RECIPES.get(stage, PAPER_RECIPES["pretrain"])
    deviations: list[str] = [] if paper_experiment else ["experiment"]
    deviations += [d for d in data_deviations(datamodule) if d not in deviations]
    epochs = int(cfg.trainer.get("max_epochs") or -1)
    if epochs != paper["epochs"] or cfg.trainer.get("max_steps", -1) not in (-1, None) \
            or cfg.trainer.get("max_time") is not None:
        deviations.append("epochs")
    if cfg.module.get("schedule_steps") is not None:
        deviations.append("schedule")
    if any(not math.isclose(float(cfg.module.get(key, paper_value)), paper_value, rel_tol=1e-9)
           for key, paper_value in PAPER_OPTIMISER.items()):
        deviations.append("optimiser")
    if (int(cfg.module.train_iters), int(cfg.module.eval_iters)) != (paper["train_iters"], paper["eval_iters"]):
        deviations.append("iterations")
    if str(cfg.get("precision") or "fp32") != paper["precision"]:
        deviations.append("precision")
    if cfg.get("model") is not None and cfg.model.get("encoder_centred_init") and not cfg.get("init_from"):
        deviations.append("initialisation")
    world = int(world_size) if world_size is not None else configured_world_size(cfg.trainer)
    per_device = int(getattr(datamodule, "batch_size", None) or cfg.get("data", {}).get("batch_size") or 1)
    accumulate = int(cfg.trainer.get("accumulate_grad_batches") or 1)
    global_batch = per_device * world * accumulate
    sync = bool(cfg.trainer.get("sync_batchnorm", False)) and world > 1
    bn_frames = per_device * (world if sync else 1)
    if global_batch != PAPER_BATCH:
        deviations.append("batch")
    if world != 1:
        deviations.append("world size")
    if bn_frames != PAPER_BATCH:
        deviations.append("batchnorm")
    record_epochs: dict[str, Any] = {"run": epochs, "paper": paper["epochs"]}
    if cfg.trainer.get("max_steps", -1) not in (-1, None):
        record_epochs["run_steps"] = int(cfg.trainer.max_steps)
    if "official_readme_epochs" in paper:
        record_epochs["official_readme"] = paper["official_readme_epochs"]
    record = {"paper": not deviations, "experiment": stage, "paper_experiment": paper_experiment,
              "deviations": deviations, "epochs": record_epochs,
              "batch": {"per_device": per_device, "world_size": world, "accumulate_grad_batches": accumulate,
                        "global": global_batch, "paper": PAPER_BATCH},
              "batchnorm": {"sync": sync, "frames": bn_frames, "paper": PAPER_BATCH}}
    rule = cfg.module.get("lr_scaling")
    if rule is not None:
        lr = float(cfg.module.get("lr", PAPER_OPTIMISER["lr"]))
        record["scaling"] = {"rule": str(rule), "base_lr": lr, "lr": scaled_lr(lr, str(rule), global_batch),
                             "global_batch": global_batch}
    return record
