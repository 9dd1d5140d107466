"""Whether a run follows the paper's recipe, and each way it does not: the ``recipe`` record of its config.yaml.

The record, for the report to read::

    recipe:
      paper: false                 # true only when deviations is empty
      experiment: pretrain         # the paper stage compared with (a run of no paper experiment: its stage)
      paper_experiment: true       # the run named experiment=pretrain / finetune
      deviations: [data, epochs]   # by name, see below
      epochs: {run: 15, paper: 15, official_readme: 16}

Deviation names: ``experiment`` (no paper experiment was named), the datamodule's own (``recipe_deviations()``:
``data``, ``validation frames``, ``grids``; a datamodule without that method counts as ``data``), ``epochs``
(``trainer.max_epochs`` against the paper's, or a step or time limit), ``schedule`` (``module.schedule_steps``: a
one-cycle not laid out over the run), ``optimiser`` (``module.lr``, ``weight_decay``, ``eps`` or ``pct_start``
against the paper's AdamW and one-cycle: 5e-4, 1e-5, 1e-8, 1 %), ``iterations`` (``module.train_iters`` /
``eval_iters`` against 12 / 12), ``precision`` (against the official fp16 autocast with a gradient scaler,
``precision=fp16-mixed``) and ``initialisation`` (``model.encoder_centred_init`` against PyTorch's default).
"""

from __future__ import annotations

import math
from typing import Any

from omegaconf import DictConfig

from romnistereo.training.precision import OFFICIAL_PRECISION

#: The paper's recipe per stage. The finetune's 15 epochs are the paper's; the official README says 16.
PAPER_RECIPES: dict[str, dict[str, Any]] = {
    "pretrain": {"epochs": 30, "train_iters": 12, "eval_iters": 12, "precision": OFFICIAL_PRECISION},
    "finetune": {"epochs": 15, "official_readme_epochs": 16, "train_iters": 12, "eval_iters": 12,
                 "precision": OFFICIAL_PRECISION},
}


#: The paper's optimiser and schedule (AdamW, one-cycle peak and warm-up fraction), as the module's keys.
PAPER_OPTIMISER: dict[str, float] = {"lr": 5e-4, "weight_decay": 1e-5, "eps": 1e-8, "pct_start": 0.01}


def data_deviations(datamodule: object) -> list[str]:
    """The datamodule's ``recipe_deviations()``, or ``["data"]`` for one that has no such method."""
    fn = getattr(datamodule, "recipe_deviations", None)
    return [str(d) for d in fn()] if callable(fn) else ["data"]


def recipe_record(cfg: DictConfig, datamodule: object, experiment: str | None) -> dict[str, Any]:
    """The ``recipe`` record (see the module docstring) of a run of ``cfg`` on ``datamodule``.

    Args:
        experiment: the experiment the run named (Hydra's ``experiment`` choice), None when unknown.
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
    record_epochs: dict[str, Any] = {"run": epochs, "paper": paper["epochs"]}
    if cfg.trainer.get("max_steps", -1) not in (-1, None):
        record_epochs["run_steps"] = int(cfg.trainer.max_steps)
    if "official_readme_epochs" in paper:
        record_epochs["official_readme"] = paper["official_readme_epochs"]
    return {"paper": not deviations, "experiment": stage, "paper_experiment": paper_experiment,
            "deviations": deviations, "epochs": record_epochs}
