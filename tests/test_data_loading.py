"""The training loader: augmentation drawn per epoch, rank sharding, exact resume through ``trainer.fit``, workers."""

from __future__ import annotations

import hashlib
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import lightning as L
import pytest
import torch
from lightning.pytorch.callbacks import ModelCheckpoint

from romnistereo.data import loading
from romnistereo.data.datamodule import OmniMVSDataModule
from romnistereo.data.loading import EpochSampler, ResumableDataLoader, available_cpus, default_num_workers

from conftest import TINY_EQUI, TINY_N

Step = tuple[int, tuple[int, ...], str]  # (epoch, frames of the batch, digest of its images)


def _datamodule(root: Path, **kwargs: Any) -> OmniMVSDataModule:
    options: dict[str, Any] = {"equirect_size": TINY_EQUI, "num_invdepth": TINY_N, "num_workers": 0,
                               "max_val_frames": 0, "seed": 5}
    return OmniMVSDataModule(root, ["tiny"], ["tiny"], **(options | kwargs))


def _digest(images: torch.Tensor) -> str:
    return hashlib.sha256(images.numpy().tobytes()).hexdigest()[:16]


class _Recorder(L.Callback):
    """The frames and images of every training batch, in the order the training loop got them."""

    def __init__(self) -> None:
        self.steps: list[Step] = []

    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any,
                             batch_idx: int) -> None:
        self.steps.append((trainer.current_epoch, tuple(int(f) for f in batch["frame"]), _digest(batch["images"])))


class _Toy(L.LightningModule):
    """One weight: enough for the loops, optimiser and checkpoints; the data is what is under test."""

    def __init__(self) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.ones(()))

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        return (self.w * batch["images"].mean()) ** 2

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.SGD(self.parameters(), lr=0.1)


def _fit(dm: OmniMVSDataModule, max_steps: int, root: Path, ckpt_path: Path | None = None,
         callbacks: tuple[L.Callback, ...] = ()) -> list[Step]:
    recorder = _Recorder()
    trainer = L.Trainer(max_steps=max_steps, accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, limit_val_batches=0, default_root_dir=root,
                        callbacks=[recorder, *callbacks], enable_checkpointing=bool(callbacks))
    trainer.fit(_Toy(), datamodule=dm, ckpt_path=ckpt_path)
    return recorder.steps


# -------------------------------------------------------------------------------------- augmentation per epoch


def _epochs(loader: torch.utils.data.DataLoader, epochs: int) -> list[dict[int, str]]:
    """Per epoch: frame -> digest of its augmented images, with Lightning's per-epoch ``set_epoch`` call."""
    from lightning.fabric.utilities.data import _set_sampler_epoch

    out = []
    for epoch in range(epochs):
        _set_sampler_epoch(loader, epoch)
        out.append({int(b["frame"][0]): _digest(b["images"]) for b in loader})
    return out


def test_augmentation_is_drawn_anew_each_epoch_the_same_for_any_workers(tiny_dataset: Callable[..., Path]) -> None:
    root = tiny_dataset(frames=6, test=2).parent
    runs = {}
    for workers in (0, 2):  # 2: persistent workers, whose dataset copies never see the main process's calls
        dm = _datamodule(root, num_workers=workers, augment=True)
        runs[workers] = _epochs(dm.train_dataloader(), 3)
    e0, e1, e2 = runs[0]
    assert set(e0) == set(e1) == {1, 2, 3, 4}
    assert all(e0[f] != e1[f] and e1[f] != e2[f] for f in e0), "a frame got the same augmentation in two epochs"
    assert runs[2] == runs[0]
    again = _epochs(_datamodule(root, augment=True).train_dataloader(), 2)
    assert again == runs[0][:2]
    other_seed = _epochs(_datamodule(root, augment=True, seed=6).train_dataloader(), 1)[0]
    assert all(other_seed[f] != e0[f] for f in e0)


def test_validation_and_test_frames_are_never_augmented(tiny_dataset: Callable[..., Path]) -> None:
    root = tiny_dataset(frames=6, test=2).parent
    dm = _datamodule(root, augment=True, max_val_frames=None)
    plain = _datamodule(root, augment=False, max_val_frames=None)
    for split in ("val", "test"):
        for a, b in zip(dm.datasets(split), plain.datasets(split)):
            assert all(torch.equal(a[i]["images"], b[i]["images"]) for i in range(len(a)))


# -------------------------------------------------------------------------------------- sharding


@pytest.mark.parametrize("world", [2, 3])
def test_ranks_share_each_epoch_without_repeats(world: int) -> None:
    epochs = []
    for epoch in range(2):
        shards = []
        for rank in range(world):
            sampler = EpochSampler(10, seed=1, rank=rank, world_size=world)
            sampler.set_epoch(epoch)
            shards.append(list(sampler))
        assert {len(s) for s in shards} == {10 // world}  # the same batch count on every rank (DDP needs it)
        frames = [i for s in shards for i, e in s if e == epoch]
        assert len(frames) == len(set(frames)) == 10 // world * world
        epochs.append(frames)
    assert epochs[0] != epochs[1]
    # The global order does not depend on the world size: rank r takes positions r, r + w, ...
    assert [i for i, _ in EpochSampler(10, seed=1)] == EpochSampler(10, seed=1).order(0)


def test_a_resume_point_is_kept_across_a_change_of_world_size() -> None:
    first = EpochSampler(12, seed=3, rank=0, world_size=2)
    iter(first)
    state = first.state_dict(consumed_on_rank=2, epoch_done=False)  # 2 frames per rank: 4 of the order done
    assert state["consumed"] == 4 and state["epoch"] == 0
    rest = []
    for rank in range(4):
        sampler = EpochSampler(12, seed=3, rank=rank, world_size=4)
        sampler.load_state_dict(state)
        rest += [i for i, _ in sampler]
    assert sorted(rest) == sorted(first.order(0)[4:])


def test_a_checkpoint_of_another_dataset_size_is_refused() -> None:
    state = EpochSampler(12).state_dict(0, epoch_done=False)
    with pytest.raises(ValueError, match="12 frames, this run's has 10"):
        EpochSampler(10).load_state_dict(state)


# -------------------------------------------------------------------------------------- resume through trainer.fit


@pytest.mark.parametrize("workers", [0, 2])
def test_a_resumed_run_trains_on_the_frames_a_never_stopped_run_does(
    tiny_dataset: Callable[..., Path], tmp_path: Path, workers: int
) -> None:
    """10 train frames, batches of 2: 5 steps an epoch. Checkpoints after steps 7 (mid-epoch 1) and 5 (the last
    batch of epoch 0: the resume starts epoch 1); each resume continues exactly as the uninterrupted run went.

    A checkpoint written in ``on_train_epoch_end`` is left out: Lightning 2.6 resumes it with one extra batch in
    the finished epoch (``batch_idx`` 5 of 5) and numbers the next epoch one higher, whatever the loader.
    """
    root = tiny_dataset(frames=12, test=2).parent

    def dm() -> OmniMVSDataModule:
        return _datamodule(root, num_workers=workers, augment=True, batch_size=2)

    ckpts = tmp_path / "ckpt"
    steps = ModelCheckpoint(dirpath=ckpts, filename="{step}", every_n_train_steps=1, save_top_k=-1,
                            save_on_train_epoch_end=False)
    full = _fit(dm(), 13, tmp_path / "full", callbacks=(steps,))
    assert len(full) == 13 and [e for e, _, _ in full] == [0] * 5 + [1] * 5 + [2] * 3
    assert sorted(f for _, fr, _ in full[:5] for f in fr) == list(range(1, 11))  # each frame once per epoch
    assert full[:5] != full[5:10]
    for name, done in (("step=7.ckpt", 7), ("step=5.ckpt", 5)):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            resumed = _fit(dm(), 13, tmp_path / name, ckpt_path=ckpts / name)
        assert resumed == full[done:], name
        assert not [w for w in caught if "not resumable" in str(w.message)]


def test_the_loader_counts_delivered_batches_not_prefetched_ones(tiny_dataset: Callable[..., Path]) -> None:
    root = tiny_dataset(frames=12, test=2).parent
    loader = _datamodule(root, num_workers=2, batch_size=2).train_dataloader()
    assert isinstance(loader, ResumableDataLoader)
    it = iter(loader)
    first = [next(it)["frame"] for _ in range(2)]  # the workers have prefetched more by now
    state = loader.state_dict()
    assert state["epoch"] == 0 and state["consumed"] == 4
    fresh = _datamodule(root, num_workers=0, batch_size=2).train_dataloader()
    fresh.load_state_dict(state)
    rest = [b["frame"] for b in fresh]
    whole = [b["frame"] for b in _datamodule(root, num_workers=0, batch_size=2).train_dataloader()]
    assert first + rest == whole
    del it


# -------------------------------------------------------------------------------------- worker counts


def test_worker_counts_follow_the_cpus_the_process_may_use(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(loading.os, "cpu_count", lambda: 128)
    monkeypatch.setattr(loading.os, "sched_getaffinity", lambda pid: set(range(3)), raising=False)
    monkeypatch.delenv("SLURM_CPUS_PER_TASK", raising=False)
    assert available_cpus() == 3 and default_num_workers() == 2
    monkeypatch.setenv("SLURM_CPUS_PER_TASK", "2")
    assert available_cpus() == 2 and default_num_workers() == 1
    monkeypatch.setattr(loading.os, "sched_getaffinity", lambda pid: set(range(64)), raising=False)
    monkeypatch.setenv("SLURM_CPUS_PER_TASK", "8")
    assert available_cpus() == 8 and default_num_workers() == 4
    monkeypatch.setenv("SLURM_CPUS_PER_TASK", "1")
    assert default_num_workers() == 0
    monkeypatch.setenv("SLURM_CPUS_PER_TASK", "")
    assert available_cpus() == 64


def test_the_datamodule_takes_its_default_workers_from_the_affinity(
    tiny_dataset: Callable[..., Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(loading.os, "cpu_count", lambda: 128)
    monkeypatch.setattr(loading.os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    monkeypatch.delenv("SLURM_CPUS_PER_TASK", raising=False)
    assert _datamodule(tiny_dataset().parent, num_workers=None).num_workers == 1


# -------------------------------------------------------------------------------------- DDP

_DDP_SCRIPT = '''
import hashlib, json, sys
import lightning as L
import torch
from romnistereo.data.datamodule import OmniMVSDataModule

root, out, equi_h, equi_w, n_inv = sys.argv[1], sys.argv[2], *map(int, sys.argv[3:6])

class Toy(L.LightningModule):
    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.ones(()))
        self.seen = []
    def training_step(self, batch, batch_idx):
        for f, img in zip(batch["frame"], batch["images"]):
            self.seen.append([self.current_epoch, int(f), hashlib.sha256(img.numpy().tobytes()).hexdigest()[:16]])
        return (self.w * batch["images"].mean()) ** 2
    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)

dm = OmniMVSDataModule(root, ["tiny"], ["tiny"], equirect_size=(equi_h, equi_w), num_invdepth=n_inv, num_workers=1,
                       max_val_frames=0, augment=True, seed=5)
model = Toy()
trainer = L.Trainer(accelerator="cpu", devices=2, strategy="ddp", max_epochs=2, logger=False, limit_val_batches=0,
                    enable_progress_bar=False, enable_model_summary=False, enable_checkpointing=False,
                    use_distributed_sampler=False)
trainer.fit(model, datamodule=dm)
with open(f"{out}.{trainer.global_rank}.json", "w") as fh:
    json.dump(model.seen, fh)
'''


@pytest.mark.slow
def test_under_ddp_each_frame_is_seen_once_an_epoch_with_its_own_draw(
    tiny_dataset: Callable[..., Path], tmp_path: Path
) -> None:
    """Two gloo ranks (``strategy=ddp`` re-runs the script per rank), one persistent worker each."""
    import json
    import subprocess
    import sys

    root = tiny_dataset(frames=12, test=2).parent
    script = tmp_path / "ddp_fit.py"
    script.write_text(_DDP_SCRIPT)
    out = tmp_path / "seen"
    proc = subprocess.run([sys.executable, str(script), str(root), str(out), str(TINY_EQUI[0]), str(TINY_EQUI[1]),
                           str(TINY_N)], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ranks = [json.loads(Path(f"{out}.{r}.json").read_text()) for r in range(2)]
    assert len(ranks[0]) == len(ranks[1]) == 10  # 5 frames per rank and epoch
    train = _datamodule(root, augment=True).datasets("train")[0]
    for epoch in range(2):
        frames = [f for seen in ranks for e, f, _ in seen if e == epoch]
        assert sorted(frames) == list(range(1, 11))
    for e, f, digest in ranks[0] + ranks[1]:
        assert digest == _digest(train[(train.frames.index(f), e)]["images"]), (e, f)
