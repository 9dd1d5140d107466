"""The one precision key: its mapping onto trainer.precision and the model, refusals, and old configs loading."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import lightning as L
import pytest
import torch
import yaml
from hydra import compose, initialize_config_dir

from romnistereo.inference import load_for_inference
from romnistereo.training import run as train_run
from romnistereo.training.module import RomniStereoModule
from romnistereo.training.precision import (
    PrecisionError,
    RegionalMixedPrecision,
    apply_precision,
    precision_plugin,
)

from conftest import CONF, TINY_N, compose_tiny_train


def _cfg(*overrides: str):  # noqa: ANN202 - a DictConfig
    with initialize_config_dir(str(CONF), version_base="1.3"):
        return compose("train", overrides=[f"data.num_invdepth={TINY_N}", *overrides])


@pytest.mark.parametrize(("name", "trainer", "model", "mixed"), [
    ("fp32", "32-true", "fp32", False), ("bf16", "bf16-mixed", "bf16", False),
    ("fp16-mixed", "16-mixed", "fp32", True),
])
def test_one_key_sets_trainer_and_model(name: str, trainer: str, model: str, mixed: bool) -> None:
    cfg = _cfg(f"precision={name}", "trainer=gpu")
    assert apply_precision(cfg, cuda_available=True) == name
    assert (cfg.trainer.precision, cfg.model.precision, cfg.model.mixed_precision) == (trainer, model, mixed)


def test_the_official_mixed_precision_is_one_switch() -> None:
    for experiment in ("pretrain", "finetune"):
        cfg = _cfg(f"experiment={experiment}", "precision=fp16-mixed")
        apply_precision(cfg, cuda_available=True)
        assert (cfg.trainer.precision, cfg.model.mixed_precision, cfg.model.precision) == ("16-mixed", True, "fp32")


def test_combinations_that_cannot_work_are_refused_by_key() -> None:
    with pytest.raises(PrecisionError, match=r"precision=fp16-mixed needs a CUDA device \(trainer=gpu\)"):
        apply_precision(_cfg("precision=fp16-mixed"), cuda_available=True)  # trainer=cpu
    with pytest.raises(PrecisionError, match="precision=fp16-mixed needs a CUDA device"):
        apply_precision(_cfg("precision=fp16-mixed", "trainer=gpu"), cuda_available=False)
    # The old keys alone: fp16 autocast without a gradient scaler is not a setting any more.
    with pytest.raises(PrecisionError, match="model.mixed_precision=True contradict precision=fp32: set "
                                             "precision=fp16-mixed"):
        apply_precision(_cfg("model.mixed_precision=true"), cuda_available=True)
    with pytest.raises(PrecisionError, match="trainer.precision=16-mixed contradicts precision=fp32: set "
                                             "precision=fp16-mixed instead"):
        apply_precision(_cfg("trainer.precision=16-mixed"), cuda_available=True)


def test_mixed_precision_plugins_leave_autocast_to_the_model() -> None:
    fp16 = precision_plugin("16-mixed", "gpu")
    assert isinstance(fp16, RegionalMixedPrecision) and fp16.scaler is not None  # Lightning's GradScaler
    bf16 = precision_plugin("bf16-mixed", "cpu")
    assert isinstance(bf16, RegionalMixedPrecision) and bf16.scaler is None
    for plugin in (fp16, bf16):
        with plugin.train_step_context():
            assert not torch.is_autocast_enabled("cpu") and not torch.is_autocast_enabled("cuda")
    assert precision_plugin("32-true", "cpu") is None


def test_bf16_run_records_the_key_and_trains(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    cfg = compose_tiny_train(tiny_dataset().parent, tmp_path / "run", "precision=bf16", "trainer.max_steps=2",
                             "test=false")
    run_dir = train_run.run(cfg)
    saved = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert (saved["precision"], saved["trainer"]["precision"], saved["model"]["precision"]) == \
        ("bf16", "bf16-mixed", "bf16")
    ckpt = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["global_step"] == 2
    assert RomniStereoModule.load_from_checkpoint(run_dir / "checkpoints" / "last.ckpt").net.precision == "bf16"


def test_old_configs_with_the_model_keys_keep_loading(tmp_path: Path) -> None:
    # A checkpoint of a run made with model.mixed_precision=true and no top-level precision key.
    cfg = _cfg("model.mixed_precision=true", "model.iters=2")
    module = RomniStereoModule(net=cfg.model, train_iters=2, eval_iters=2,
                               data_spec={"equirect_size": [8, 32], "num_invdepth": TINY_N, "phi_deg": 45.0,
                                          "use_rgb": False})
    trainer = L.Trainer(logger=False, enable_progress_bar=False, enable_model_summary=False, max_steps=0)
    trainer.strategy.connect(module)
    path = tmp_path / "old.ckpt"
    trainer.save_checkpoint(path)
    loaded = RomniStereoModule.load_from_checkpoint(path)
    assert loaded.net.mixed_precision is True
    net, spec = load_for_inference(path, device="cpu")
    assert net.mixed_precision is True and spec.num_invdepth == TINY_N


def test_fp16_scaler_survives_a_skipped_step(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    """module.nonfinite_loss=skip under fp16-mixed's GradScaler (a real one, on the CPU): the NaN step keeps the
    weights and AdamW's state, goes through the scaler (its scale backs off once) and the next steps train."""
    from romnistereo.data.datamodule import OmniMVSDataModule

    from conftest import TINY_EQUI
    from test_runs_ddp import NaNOnRank, WeightTrace, weight_changes

    root = tiny_dataset().parent  # 3 training frames
    dm = OmniMVSDataModule(root, ["tiny"], ["tiny"], equirect_size=TINY_EQUI, num_invdepth=TINY_N, augment=False,
                           num_workers=0, val_fraction=0.25)
    module = RomniStereoModule(net=_cfg("model.iters=2").model, train_iters=2, eval_iters=2, nonfinite_loss="skip")
    trace = tmp_path / "weights.jsonl"
    trainer = L.Trainer(accelerator="cpu", devices=1, plugins=[precision_plugin("16-mixed", "cpu")], max_steps=3,
                        gradient_clip_val=1.0, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, limit_val_batches=0,
                        callbacks=[NaNOnRank(rank=0, batch_idx=1), WeightTrace(str(trace))])
    with pytest.warns(UserWarning, match="skipping the update: non-finite training loss nan at global step 1"):
        trainer.fit(module, datamodule=dm)
    assert trainer.global_step == 3
    assert weight_changes(trace) == [False, True]  # batch 1 kept batch 0's weights, batch 2 trained
    scaler = trainer.precision_plugin.scaler
    assert scaler.get_scale() == 2.0 ** 16 * scaler.get_backoff_factor()
    assert {int(s["step"]) for s in trainer.optimizers[0].state.values()} == {2}
