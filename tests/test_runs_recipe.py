"""The recipe record of a run's config.yaml: paper or not, and each deviation by name."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import lightning as L
import pytest
import yaml
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from omegaconf import OmegaConf

from romnistereo.apps.common import register_resolvers
from romnistereo.training import run as train_run
from romnistereo.training.module import RomniStereoModule
from romnistereo.training.network import build_network
from romnistereo.training.recipe import recipe_record, scaled_lr

from conftest import CONF, TINY_N, compose_tiny_train


class _DataModule:
    def __init__(self, deviations: list[str]) -> None:
        self.deviations = deviations

    def recipe_deviations(self) -> list[str]:
        return self.deviations


def _cfg(*overrides: str):  # noqa: ANN202 - a DictConfig
    with initialize_config_dir(str(CONF), version_base="1.3"):
        return compose("train", overrides=[f"data.num_invdepth={TINY_N}", *overrides])


#: The record's batch and BatchNorm parts of the official training: one frame per step on one GPU.
OFFICIAL_BATCH = {"per_device": 1, "world_size": 1, "accumulate_grad_batches": 1, "global": 1, "paper": 1}
OFFICIAL_BATCHNORM = {"sync": False, "frames": 1, "paper": 1}


def test_paper_experiments_follow_the_recipe_when_the_data_does() -> None:
    # The experiments as given: the official fp16-mixed (and, for the fine-tune, shared grids) by default.
    record = recipe_record(_cfg("experiment=pretrain"), _DataModule([]), "pretrain", world_size=1)
    assert record == {"paper": True, "experiment": "pretrain", "paper_experiment": True, "deviations": [],
                      "epochs": {"run": 30, "paper": 30}, "batch": OFFICIAL_BATCH,
                      "batchnorm": OFFICIAL_BATCHNORM}
    finetune = recipe_record(_cfg("experiment=finetune"), _DataModule([]), "finetune")
    assert finetune["paper"] and finetune["epochs"] == {"run": 15, "paper": 15, "official_readme": 16}


def test_paper_experiments_default_to_the_official_precision_and_grids() -> None:
    register_resolvers()
    pre, fine = _cfg("experiment=pretrain"), _cfg("experiment=finetune", "paths.data_root=/nowhere")
    assert pre.precision == "fp16-mixed" and fine.precision == "fp16-mixed"
    assert fine.data.shared_grids == "first" and pre.data.shared_grids is None  # one train set: nothing to share
    assert "grids" not in instantiate(fine.data).recipe_deviations()  # the real datamodule agrees
    # The other choices stay switches, recorded as deviations.
    fp32 = _cfg("experiment=pretrain", "precision=fp32")
    assert fp32.precision == "fp32"
    assert recipe_record(fp32, _DataModule([]), "pretrain")["deviations"] == ["precision"]
    own = _cfg("experiment=finetune", "data.shared_grids=null", "paths.data_root=/nowhere")
    assert "grids" in instantiate(own.data).recipe_deviations()
    # The CPU-sized profile stays fp32 with each preset's own grids.
    synthetic = _cfg("experiment=finetune", "profile=synthetic")
    assert synthetic.precision == "fp32" and synthetic.data.shared_grids is None


def test_more_processes_name_batch_world_size_and_batchnorm() -> None:
    # 8 GPUs of trainer=ddp (SyncBatchNorm): 8 frames per step and per BatchNorm statistic, 1 in the official code.
    cfg = _cfg("experiment=pretrain", "trainer=ddp", "trainer.devices=8")
    for world_size in (None, 8):  # from the config, and as the trainer resolves it
        record = recipe_record(cfg, _DataModule([]), "pretrain", world_size=world_size)
        assert record["paper"] is False and record["deviations"] == ["batch", "world size", "batchnorm"]
        assert record["batch"] == {**OFFICIAL_BATCH, "world_size": 8, "global": 8}
        assert record["batchnorm"] == {"sync": True, "frames": 8, "paper": 1}
        assert "scaling" not in record  # the paper's peak rate, unscaled
    # Without the sync each rank normalises its own frame, as the official batch of 1 does.
    unsynced = recipe_record(_cfg("experiment=pretrain", "trainer=ddp", "trainer.devices=8",
                                  "trainer.sync_batchnorm=false"), _DataModule([]), "pretrain")
    assert unsynced["deviations"] == ["batch", "world size"] and unsynced["batchnorm"] == OFFICIAL_BATCHNORM
    # Two nodes of 4.
    nodes = recipe_record(_cfg("experiment=pretrain", "trainer=ddp", "trainer.devices=4", "trainer.num_nodes=2"),
                          _DataModule([]), "pretrain")
    assert nodes["batch"]["world_size"] == 8 and nodes["batch"]["global"] == 8


def test_gradient_accumulation_and_per_device_batch_are_recorded() -> None:
    acc = recipe_record(_cfg("experiment=pretrain", "+trainer.accumulate_grad_batches=2"), _DataModule([]),
                        "pretrain", world_size=1)
    assert acc["deviations"] == ["batch"]  # each BatchNorm statistic still over one frame
    assert acc["batch"] == {**OFFICIAL_BATCH, "accumulate_grad_batches": 2, "global": 2}
    assert acc["batchnorm"] == OFFICIAL_BATCHNORM
    # A per-device batch of 2 (the real datamodule names it "data" too) on 4 ranks, accumulating 3: 24 per step.
    big = recipe_record(_cfg("experiment=pretrain", "trainer=ddp", "trainer.devices=4", "data.batch_size=2",
                             "+trainer.accumulate_grad_batches=3"), _DataModule([]), "pretrain")
    assert big["batch"] == {"per_device": 2, "world_size": 4, "accumulate_grad_batches": 3, "global": 24, "paper": 1}
    assert big["batchnorm"] == {"sync": True, "frames": 8, "paper": 1}


def test_the_multi_gpu_setting_records_its_rule() -> None:
    cfg = _cfg("experiment=pretrain", "trainer=ddp_paper", "trainer.devices=8")
    assert cfg.trainer.strategy.process_group_backend == "nccl" and cfg.trainer.sync_batchnorm is False
    record = recipe_record(cfg, _DataModule([]), "pretrain", world_size=8)
    # Still not the paper's batch, and said so; the rate follows the recorded rule, module.lr stays the paper's.
    assert record["paper"] is False and record["deviations"] == ["batch", "world size"]
    assert record["batchnorm"] == OFFICIAL_BATCHNORM
    assert record["scaling"] == {"rule": "sqrt", "base_lr": 5e-4, "lr": pytest.approx(5e-4 * 8 ** 0.5),
                                 "global_batch": 8}
    assert scaled_lr(5e-4, "linear", 8) == pytest.approx(4e-3) and scaled_lr(5e-4, None, 8) == 5e-4
    with pytest.raises(ValueError, match="module.lr_scaling=cube: expected null, sqrt or linear"):
        scaled_lr(5e-4, "cube", 8)


def test_the_module_peaks_at_the_scaled_rate() -> None:
    # The one-cycle's peak under lr_scaling=sqrt with 4 batches accumulated per step: 5e-4 x sqrt(4).
    module = RomniStereoModule(net=_cfg("model.iters=2").model, lr_scaling="sqrt", schedule_steps=100)
    module.trainer = L.Trainer(accelerator="cpu", devices=1, accumulate_grad_batches=4, logger=False,
                               enable_progress_bar=False, enable_model_summary=False)
    sched = module.configure_optimizers()["lr_scheduler"]["scheduler"]
    assert sched.optimizer.param_groups[0]["max_lr"] == pytest.approx(1e-3)
    plain = RomniStereoModule(net=_cfg("model.iters=2").model, schedule_steps=100)
    plain.trainer = module.trainer
    assert plain.configure_optimizers()["lr_scheduler"]["scheduler"].optimizer.param_groups[0]["max_lr"] == 5e-4


def test_each_deviation_is_named() -> None:
    cfg = _cfg("experiment=finetune", "trainer.max_epochs=16", "module.train_iters=8", "precision=fp32")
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
    run_dir = train_run.run(cfg)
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
