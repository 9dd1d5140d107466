"""Lightning's loop counters in a checkpoint, put in the form its restart resumes exactly.

Lightning saves a checkpoint at a training epoch's end (the epoch checkpoint, the step checkpoint of the epoch's
last batch, a requeue's save after that batch) with the epoch counted as processed but not completed. A run
bounded by ``trainer.max_steps`` (iteration-based training, which Lightning always restarts) resumed from it goes
on with that finished epoch: it trains one more batch in it, outside the epoch's frame order, and every later
epoch then takes the frame order of the next one. Lightning's restart does handle a save made inside
``on_train_batch_end`` of an epoch's last batch (the batch not yet counted as completed, nor as stepped for the
loggers): it starts the next epoch. :func:`as_batch_end` rewrites the first form into the second. The two runs
agree from there on: the validation that ran between the two points is not run again, and runs bounded by their
epochs resume as before.
"""

from __future__ import annotations

from typing import Any

_FIT = "fit_loop"
_EPOCH = "epoch_progress"
_BATCH = "epoch_loop.batch_progress"
_STEPPED = "epoch_loop.state_dict"


def _is_epoch_end(fit: dict[str, Any]) -> bool:
    """Whether the fit loop's counters are those of a save at a training epoch's end (after its last batch)."""
    epochs = fit.get(_EPOCH, {}).get("total", {})
    batches = fit.get(_BATCH, {})
    done = batches.get("total", {})
    return (bool(batches.get("is_last_batch"))
            and epochs.get("ready") == epochs.get("started") == epochs.get("processed")
            and epochs.get("completed") == epochs.get("processed", 0) - 1
            and done.get("ready") == done.get("started") == done.get("processed") == done.get("completed"))


def as_batch_end(checkpoint: dict[str, Any]) -> bool:
    """Rewrite, in place, the loop counters of a checkpoint saved at a training epoch's end into those of a save at
    the end of that epoch's last batch; return whether it was one (other checkpoints are left as they are)."""
    fit = checkpoint.get("loops", {}).get(_FIT)
    if not isinstance(fit, dict) or not _is_epoch_end(fit):
        return False
    for part in ("total", "current"):
        fit[_EPOCH][part]["processed"] -= 1
        fit[_BATCH][part]["completed"] -= 1
    stepped = fit.get(_STEPPED, {})
    if "_batches_that_stepped" in stepped:
        stepped["_batches_that_stepped"] -= 1  # counted after on_train_batch_end, so not yet at the batch's end
    return True
