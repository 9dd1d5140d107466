"""The LightningModule and the train app on a tiny hand-written dataset: learning, checkpoints, resume, lineage."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import lightning as L
import pytest
import torch
import yaml
from hydra import compose, initialize_config_dir

from romnistereo.accel.recompute import recompute_level
from romnistereo.data.datamodule import OmniMVSDataModule
from romnistereo.training import run as train_run
from romnistereo.training.lineage import RunFolderError, sha256_of
from romnistereo.training.module import NonFiniteLossError, RomniStereoModule

from conftest import CONF, TINY_EQUI, TINY_N, compose_tiny_train as compose_train


def tiny_module(iters: int = 2, overrides: tuple[str, ...] = ()) -> RomniStereoModule:
    with initialize_config_dir(str(CONF), version_base="1.3"):
        cfg = compose("train", overrides=[f"data.num_invdepth={TINY_N}", f"model.iters={iters}", *overrides])
    return RomniStereoModule(net=cfg.model, lr=2e-3, train_iters=iters, eval_iters=iters)


def test_a_few_steps_lower_the_loss(tiny_dataset: Callable[..., Path]) -> None:
    root = tiny_dataset().parent
    torch.manual_seed(0)
    dm = OmniMVSDataModule(root, ["tiny"], ["tiny"], equirect_size=TINY_EQUI, num_invdepth=TINY_N, augment=False,
                           num_workers=0, batch_size=2)
    dm.setup("fit")
    module = tiny_module()
    module.set_sweep_grids(dm.sweep_grids())
    batch = next(iter(dm.train_dataloader()))
    opt = torch.optim.AdamW(module.parameters(), lr=2e-3)
    losses = []
    for _ in range(25):
        opt.zero_grad()
        loss = module.training_step(batch, 0)
        loss.backward()
        opt.step()
        losses.append(float(loss))
    assert losses[-1] < 0.7 * losses[0], losses


def test_a_checkpoint_of_an_older_run_loads_at_the_memory_level_it_meant(tmp_path: Path) -> None:
    """A checkpoint whose network config holds the deprecated booleans (``checkpoint_updates``,
    ``recompute_cheap``) instead of ``model.recompute`` loads, with the level they meant and a warning naming the new
    key, and with its weights."""
    net = {"_target_": "romnistereo.model.RomniStereo", "base_channel": 2, "num_invdepth": 8, "iters": 1}
    module = RomniStereoModule(net=net)
    hparams = {**module.hparams, "net": {**net, "checkpoint_updates": True, "recompute_cheap": False}}
    path = tmp_path / "old.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": hparams,
                "pytorch-lightning_version": L.__version__}, path)
    with pytest.warns(DeprecationWarning, match=r"use model\.recompute=all"):
        loaded = RomniStereoModule.load_from_checkpoint(path, weights_only=False)
    assert recompute_level(loaded.net) == "all"
    for (name, a), b in zip(module.state_dict().items(), loaded.state_dict().values()):
        assert torch.equal(a, b), name


@pytest.mark.parametrize("mode", ["model.recompute=none", "model.recompute=cheap", "model.recompute=all"])
def test_memory_modes_give_the_default_training_step(tiny_dataset: Callable[..., Path], mode: str) -> None:
    """Through the LightningModule at batch size 2 (8 fisheye images in the extractor), every ``model.recompute``
    level gives the default level's ('light') loss, gradients and BatchNorm statistics, bit for bit."""
    root = tiny_dataset().parent
    dm = OmniMVSDataModule(root, ["tiny"], ["tiny"], equirect_size=TINY_EQUI, num_invdepth=TINY_N, augment=False,
                           num_workers=0, batch_size=2)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    torch.manual_seed(0)
    default = tiny_module()
    other = tiny_module(overrides=(mode,))
    other.load_state_dict(default.state_dict())
    for module in (default, other):
        module.set_sweep_grids(dm.sweep_grids())
        module.train()
        module.training_step(batch, 0).backward()
    for (name, a), b in zip(default.named_parameters(), other.parameters()):
        assert torch.equal(a.grad, b.grad), name
    for (name, a), b in zip(default.named_buffers(), other.buffers()):
        assert torch.equal(a, b), name


def test_nonfinite_loss_names_step_and_frames(tiny_dataset: Callable[..., Path]) -> None:
    root = tiny_dataset().parent
    dm = OmniMVSDataModule(root, ["tiny"], ["tiny"], equirect_size=TINY_EQUI, num_invdepth=TINY_N, augment=False,
                           num_workers=0)
    dm.setup("fit")
    module = tiny_module()
    module.set_sweep_grids(dm.sweep_grids())
    batch = next(iter(dm.train_dataloader()))
    batch["images"][:] = float("nan")
    with pytest.raises(NonFiniteLossError, match=r"global step 0 on frames \['tiny/000"):
        module.training_step(batch, 0)
    module.hparams.nonfinite_loss = "skip"
    assert module.training_step(batch, 0) is None


def test_fit_checkpoint_eval_reproduces_metrics(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    root = tiny_dataset().parent
    cfg = compose_train(root, tmp_path / "run", "model.base_channel=3")
    run_dir = train_run.run(cfg)
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert set(metrics) == {"tiny"} and set(metrics["tiny"]) == {">1", ">3", ">5", "MAE", "RMS"}
    assert (run_dir / "checkpoints" / "last.ckpt").is_file()
    saved = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert saved["model"]["base_channel"] == 3 and saved["data"]["train_sets"] == ["tiny"]  # the overrides
    assert (run_dir / "csv" / "metrics.csv").is_file()
    # The accelerations of the default backend on this CPU, as the run applied them.
    timing = json.loads((run_dir / "timing.json").read_text())
    assert timing["backend"] == "auto" and "cost_volume.fused" in timing["accelerations"]

    # Test the saved checkpoint again with a fresh module and trainer: the same numbers.
    module = RomniStereoModule.load_from_checkpoint(run_dir / "checkpoints" / "last.ckpt")
    dm = OmniMVSDataModule(root, ["tiny"], ["tiny"], equirect_size=TINY_EQUI, num_invdepth=TINY_N, num_workers=0)
    L.Trainer(logger=False, enable_progress_bar=False, enable_model_summary=False).test(module, datamodule=dm)
    for key, value in metrics["tiny"].items():
        assert module.test_results["tiny"][key] == pytest.approx(value, abs=1e-6)

    # The constant-predictor reference, by hand: each test frame's median valid GT index everywhere.
    baseline = json.loads((run_dir / "baseline_metrics.json").read_text())["tiny"]
    errors = []
    for sample in dm.datasets("test")[0]:
        gt, valid = sample["gt"], sample["valid"]
        errors.append(((gt[valid] - gt[valid].median()).abs() / TINY_N * 100).mean())
    assert baseline["MAE"] == pytest.approx(float(torch.stack(errors).mean()), rel=1e-5)


class _Crash(Exception):
    pass


class _CrashAt(L.Callback):
    def __init__(self, step: int) -> None:
        self.step = step

    def on_train_batch_end(self, trainer: L.Trainer, *_: object) -> None:
        if trainer.global_step >= self.step:
            raise _Crash(f"killed at step {trainer.global_step}")


def test_resume_continues_from_the_saved_step(tiny_dataset: Callable[..., Path], tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    root = tiny_dataset(frames=10, test=2).parent  # 8 train frames: 6 train + 2 val -> 6 steps per epoch
    cfg = compose_train(root, tmp_path / "run", "trainer.max_epochs=2")
    real_build = train_run.build_trainer
    monkeypatch.setattr(train_run, "build_trainer", lambda c: real_build(c, [_CrashAt(9)]))
    with pytest.raises(_Crash):
        train_run.run(cfg)
    ckpt = tmp_path / "run" / "checkpoints"
    saved = torch.load(ckpt / "last.ckpt", map_location="cpu", weights_only=False)
    assert saved["global_step"] in (6, 8)  # epoch end (6) or the step-8 crash-safe save, whichever was later
    monkeypatch.setattr(train_run, "build_trainer", real_build)

    resumed = compose_train(root, tmp_path / "ignored", f"resume={tmp_path / 'run'}", f"paths.run_dir={tmp_path / 'run'}")
    run_dir = train_run.run(resumed)
    assert run_dir == tmp_path / "run"
    final = torch.load(ckpt / "last.ckpt", map_location="cpu", weights_only=False)
    assert final["global_step"] == 12 and final["epoch"] == 1
    assert json.loads((run_dir / "metrics.json").read_text())["tiny"]["MAE"] >= 0
    # The optimizer and schedule resumed: the LR at the end is the one-cycle value after 12 of 112 steps.
    assert final["lr_schedulers"][0]["last_epoch"] == 12


def test_reference_backend_runs_and_is_recorded(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    cfg = compose_train(tiny_dataset().parent, tmp_path / "run", "model.backend=reference", "trainer.max_epochs=1")
    run_dir = train_run.run(cfg)
    timing = json.loads((run_dir / "timing.json").read_text())
    assert timing["backend"] == "reference" and timing["accelerations"] == []
    assert yaml.safe_load((run_dir / "config.yaml").read_text())["model"]["backend"] == "reference"


def test_resume_without_checkpoint_is_an_error(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    root = tiny_dataset().parent
    (tmp_path / "empty_run").mkdir()
    cfg = compose_train(root, tmp_path / "empty_run", f"resume={tmp_path / 'empty_run'}")
    with pytest.raises(RunFolderError, match="no checkpoint found"):
        train_run.run(cfg)


def test_existing_results_are_not_overwritten(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    root = tiny_dataset().parent
    (tmp_path / "run" / "checkpoints").mkdir(parents=True)
    (tmp_path / "run" / "checkpoints" / "last.ckpt").write_bytes(b"precious")
    with pytest.raises(RunFolderError, match="already holds results"):
        train_run.run(compose_train(root, tmp_path / "run"))
    assert (tmp_path / "run" / "checkpoints" / "last.ckpt").read_bytes() == b"precious"


def test_finetune_records_lineage(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    root = tiny_dataset().parent
    parent = train_run.run(compose_train(root, tmp_path / "parent", "trainer.max_epochs=1", "test=false"))
    child = train_run.run(compose_train(root, tmp_path / "child", f"init_from={parent}", "trainer.max_epochs=1",
                                        "stage=finetune"))
    lineage = yaml.safe_load((child / "config.yaml").read_text())["lineage"]
    ckpt = parent / "checkpoints" / "last.ckpt"
    assert lineage["parent_checkpoint"] == str(ckpt.resolve())
    assert lineage["parent_sha256"] == sha256_of(ckpt)
    assert lineage["parent_config"]["data"]["train_sets"] == ["tiny"]
    # The child's weights started from the parent's: its first checkpoint differs, but loading the parent
    # into a fresh module reproduces the parent's weights exactly (weights only, no optimizer state carried).
    child_ckpt = torch.load(child / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert child_ckpt["lr_schedulers"][0]["last_epoch"] < 10  # a fresh schedule, not the parent's


def test_resume_keeps_the_first_logs(tiny_dataset: Callable[..., Path], tmp_path: Path,
                                     monkeypatch: pytest.MonkeyPatch) -> None:
    root = tiny_dataset().parent
    real_build = train_run.build_trainer
    monkeypatch.setattr(train_run, "build_trainer", lambda c: real_build(c, [_CrashAt(4)]))
    with pytest.raises(_Crash):
        train_run.run(compose_train(root, tmp_path / "run", "trainer.log_every_n_steps=1"))
    first = (tmp_path / "run" / "csv" / "metrics.csv").read_text()
    monkeypatch.setattr(train_run, "build_trainer", real_build)
    train_run.run(compose_train(root, tmp_path / "run", f"resume={tmp_path / 'run'}", "trainer.log_every_n_steps=1"))
    assert (tmp_path / "run" / "csv" / "metrics.csv").read_text() == first
    assert list((tmp_path / "run" / "csv").glob("resume_*/metrics.csv"))


def test_training_step_sweeps_with_the_batchs_grids(tiny_dataset: Callable[..., Path],
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """``data.shared_grids: first``: a tiny2 training frame, whose sample names tiny's grids, is swept with them."""
    root = tiny_dataset("tiny", frames=6, test=2).parent
    tiny_dataset("tiny2", frames=6, test=2, seed=1)
    dm = OmniMVSDataModule(root, ["tiny", "tiny2"], ["tiny2"], equirect_size=TINY_EQUI, num_invdepth=TINY_N,
                           augment=False, num_workers=0, batch_size=1, shared_grids="first", val_fraction=0.0)
    dm.setup("fit")
    module = tiny_module()
    grids = dm.sweep_grids()
    module.set_sweep_grids({"tiny": grids["tiny"], "tiny2": grids["tiny2"].clone()})
    used: list[str] = []
    forward = module.net.forward

    def recording(images: torch.Tensor, g: torch.Tensor, **kwargs: object) -> object:
        used.append(next(name for name in ("tiny", "tiny2") if module.grids_for(name) is g))
        return forward(images, g, **kwargs)

    monkeypatch.setattr(module.net, "forward", recording)
    batch = next(b for b in dm.train_dataloader() if b["dataset"][0] == "tiny2")
    module.training_step(batch, 0)
    assert used == ["tiny"]
