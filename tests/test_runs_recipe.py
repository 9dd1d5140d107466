"""The recipe record of a run's config.yaml: paper or not, and each deviation by name."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import yaml
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from romnistereo.apps import train as train_app
from romnistereo.training.network import build_network
from romnistereo.training.recipe import recipe_record

from conftest import CONF, TINY_N, compose_tiny_train


class _DataModule:
    def __init__(self, deviations: list[str]) -> None:
        self.deviations = deviations

    def recipe_deviations(self) -> list[str]:
        return self.deviations


def _cfg(*overrides: str):  # noqa: ANN202 - a DictConfig
    with initialize_config_dir(str(CONF), version_base="1.3"):
        return compose("train", overrides=[f"data.num_invdepth={TINY_N}", *overrides])


def test_paper_experiments_follow_the_recipe_when_the_data_does() -> None:
    record = recipe_record(_cfg("experiment=pretrain", "precision=fp16-mixed"), _DataModule([]), "pretrain")
    assert record == {"paper": True, "experiment": "pretrain", "paper_experiment": True, "deviations": [],
                      "epochs": {"run": 30, "paper": 30}}
    finetune = recipe_record(_cfg("experiment=finetune", "precision=fp16-mixed"), _DataModule([]), "finetune")
    assert finetune["paper"] and finetune["epochs"] == {"run": 15, "paper": 15, "official_readme": 16}


def test_each_deviation_is_named() -> None:
    cfg = _cfg("experiment=finetune", "trainer.max_epochs=16", "module.train_iters=8")  # and fp32, the default
    record = recipe_record(cfg, _DataModule(["validation frames", "grids"]), "finetune")
    assert record["paper"] is False
    assert record["deviations"] == ["validation frames", "grids", "epochs", "iterations", "precision"]
    assert record["epochs"]["run"] == 16
    # A datamodule that says nothing about the recipe counts as other data.
    assert recipe_record(_cfg("experiment=pretrain", "precision=fp16-mixed"), object(), "pretrain")["deviations"] \
        == ["data"]
    # A step budget and a one-cycle laid out past the run (the synthetic profile).
    short = recipe_record(_cfg("experiment=pretrain", "precision=fp16-mixed", "trainer.max_steps=300",
                               "module.schedule_steps=7000"), _DataModule([]), "pretrain")
    assert short["deviations"] == ["epochs", "schedule"] and short["epochs"]["run_steps"] == 300
    # Another peak rate or warm-up than the paper's AdamW one-cycle (5e-4, 1 %).
    for override in ("module.lr=1.4e-3", "module.pct_start=0.05"):
        other = recipe_record(_cfg("experiment=pretrain", "precision=fp16-mixed", override), _DataModule([]),
                              "pretrain")
        assert other["deviations"] == ["optimiser"], override
    # The centred init of the extractor's last kernel, unless weights are loaded over it.
    centred = recipe_record(_cfg("experiment=pretrain", "precision=fp16-mixed", "model.encoder_centred_init=true"),
                            _DataModule([]), "pretrain")
    assert centred["deviations"] == ["initialisation"]
    loaded = recipe_record(_cfg("experiment=finetune", "precision=fp16-mixed", "model.encoder_centred_init=true",
                                "init_from=/some/parent.ckpt"), _DataModule([]), "finetune")
    assert loaded["deviations"] == []


def test_the_main_job_is_no_paper_run() -> None:
    record = recipe_record(_cfg(), _DataModule(["data"]), "main")
    assert record["paper"] is False and record["paper_experiment"] is False
    assert record["deviations"] == ["experiment", "data", "epochs", "optimiser", "iterations", "precision"]


def test_every_run_records_it(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    cfg = compose_tiny_train(tiny_dataset().parent, tmp_path / "run", "trainer.max_steps=1", "test=false",
                             "callbacks.last_checkpoint.every_n_train_steps=50")
    run_dir = train_app.run(cfg)
    # Both checkpoint callbacks refresh the one last.ckpt (no last-v1.ckpt beside it).
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == ["epoch000.ckpt", "last.ckpt"]
    recipe = yaml.safe_load((run_dir / "config.yaml").read_text())["recipe"]
    assert recipe["paper"] is False and "data" in recipe["deviations"] and "epochs" in recipe["deviations"]


def test_the_centred_init_is_reached_from_the_model_config() -> None:
    cfg = _cfg("model.encoder_centred_init=true")
    net, _ = build_network(OmegaConf.to_container(cfg.model, resolve=True))
    assert net.encoder.layers[-1].conv.weight.mean(dim=(1, 2, 3)).abs().max() < 1e-6
    default, _ = build_network(OmegaConf.to_container(_cfg().model, resolve=True))
    assert default.encoder.layers[-1].conv.weight.mean(dim=(1, 2, 3)).abs().max() > 1e-3
