"""Checkpoint writes that never leave a truncated file under the final name, and reads that resume exactly."""

from __future__ import annotations

import os
from typing import Any

import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

from romnistereo.atomic import atomic_write
from romnistereo.training.loop_state import as_batch_end


class AtomicCheckpointIO(TorchCheckpointIO):
    """Write to a temporary file in the same folder, fsync, then rename over the target.

    A run killed during a save keeps its previous ``last.ckpt`` intact (rename is atomic on POSIX file systems).
    A checkpoint read to resume a run comes with its loop counters in the form Lightning's restart continues exactly
    (:func:`~romnistereo.training.loop_state.as_batch_end`), here rather than in a LightningModule hook that a
    subclass could override.
    """

    def save_checkpoint(self, checkpoint: dict[str, Any], path: str | os.PathLike, storage_options: Any = None) -> None:
        with atomic_write(path) as tmp, open(tmp, "wb") as f:
            torch.save(checkpoint, f)
            f.flush()
            os.fsync(f.fileno())

    def load_checkpoint(self, *args: Any, **kwargs: Any) -> dict[str, Any]:
        checkpoint = super().load_checkpoint(*args, **kwargs)
        as_batch_end(checkpoint)  # before Lightning restores its loops from it
        return checkpoint
