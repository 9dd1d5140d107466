"""The loop counters of an epoch-end checkpoint, rewritten into those of a save at the end of the epoch's last
batch (the form Lightning's restart continues with the next epoch); other checkpoints untouched."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import torch

from romnistereo.training.checkpoint_io import AtomicCheckpointIO
from romnistereo.training.loop_state import as_batch_end


def _counters(kind: str, n: int, *, started: int | None = None, processed: int | None = None,
              completed: int | None = None) -> dict[str, int]:
    out = {"ready": n, "completed": n if completed is None else completed}
    if kind in ("started", "processed"):
        out["started"] = n if started is None else started
    if kind == "processed":
        out["processed"] = n if processed is None else processed
    return out


def _checkpoint(epochs_done: int, batches: int, batch: int, *, epoch_processed: int, last: bool,
                stepped: int) -> dict[str, Any]:
    """The fit loop's counters after ``epochs_done`` epochs of ``batches`` batches and ``batch`` more."""
    total = epochs_done * batches + batch
    epoch = {"total": _counters("processed", epochs_done + 1, processed=epoch_processed, completed=epochs_done),
             "current": _counters("processed", epochs_done + 1, processed=epoch_processed, completed=epochs_done)}
    return {"loops": {"fit_loop": {
        "state_dict": {"combined_loader": [{"epoch": epochs_done + 1, "consumed": 0}]},
        "epoch_loop.state_dict": {"_batches_that_stepped": stepped},
        "epoch_loop.batch_progress": {"total": _counters("processed", total), "current": _counters("processed", batch),
                                      "is_last_batch": last},
        "epoch_progress": epoch,
    }}}


def test_an_epoch_end_save_becomes_the_save_at_its_last_batch_end() -> None:
    # After the 5th epoch of 8 batches (global step 40): what Lightning writes at on_train_epoch_end.
    ckpt = _checkpoint(4, 8, 8, epoch_processed=5, last=True, stepped=40)
    assert as_batch_end(ckpt)
    fit = ckpt["loops"]["fit_loop"]
    assert fit["epoch_progress"]["total"] == {"ready": 5, "started": 5, "processed": 4, "completed": 4}
    assert fit["epoch_progress"]["current"] == {"ready": 5, "started": 5, "processed": 4, "completed": 4}
    assert fit["epoch_loop.batch_progress"]["total"] == {"ready": 40, "started": 40, "processed": 40, "completed": 39}
    assert fit["epoch_loop.batch_progress"]["current"] == {"ready": 8, "started": 8, "processed": 8, "completed": 7}
    assert fit["epoch_loop.batch_progress"]["is_last_batch"] is True
    assert fit["epoch_loop.state_dict"]["_batches_that_stepped"] == 39
    assert fit["state_dict"] == {"combined_loader": [{"epoch": 5, "consumed": 0}]}  # the loader's own state kept


def test_other_saves_are_left_as_they_are() -> None:
    cases = {
        # mid-epoch, after batch 3 of 8 (a step checkpoint)
        "mid-epoch": _checkpoint(1, 8, 3, epoch_processed=1, last=False, stepped=11),
        # a requeue cut short mid-epoch: its epoch is not counted as processed
        "cut short": _checkpoint(1, 8, 8, epoch_processed=1, last=True, stepped=16),
        # already in the rewritten form: rewriting twice would count a batch too few
        "rewritten": _checkpoint(4, 8, 8, epoch_processed=5, last=True, stepped=40),
    }
    assert as_batch_end(cases["rewritten"])
    for name, ckpt in cases.items():
        before = copy.deepcopy(ckpt)
        assert not as_batch_end(ckpt), name
        assert ckpt == before, name
    assert not as_batch_end({"state_dict": {}})  # weights only (init_from, an export): nothing to rewrite


def test_the_trainers_checkpoint_reader_rewrites_an_epoch_end_save(tmp_path: Path) -> None:
    # Lightning reads a resumed run's checkpoint through the trainer's CheckpointIO (a LightningModule subclass
    # overriding on_load_checkpoint cannot skip it): the counters arrive rewritten, the file is left as saved.
    path = tmp_path / "last.ckpt"
    torch.save(_checkpoint(4, 8, 8, epoch_processed=5, last=True, stepped=40), path)
    loaded = AtomicCheckpointIO().load_checkpoint(path)
    assert loaded["loops"]["fit_loop"]["epoch_loop.state_dict"]["_batches_that_stepped"] == 39
    assert loaded["loops"]["fit_loop"]["epoch_progress"]["total"]["processed"] == 4
    assert torch.load(path, weights_only=False)["loops"]["fit_loop"]["epoch_progress"]["total"]["processed"] == 5
