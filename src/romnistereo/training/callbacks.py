"""Lightning callbacks of the platform."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.loggers import TensorBoardLogger, WandbLogger
from lightning.pytorch.utilities import rank_zero_only

from romnistereo.data.io import write_image
from romnistereo.visualize import colorize_invdepth, compose_figure, error_map, fisheye_montage, normalized_to_uint8

log = logging.getLogger(__name__)


class VisualizationCallback(L.Callback):
    """Save and log a picture of the first validation batch of every validation set, every ``n`` epochs.

    The picture shows the input fisheyes (2 x 2, from the batch's normalised images), the predicted inverse-depth
    index as a colour map and, where the batch has valid GT, the GT colour map and the error map (index error,
    0..10). It is written to ``<trainer.default_root_dir>/vis/epoch{E:03d}_{dataset}.png`` and logged to every
    :class:`WandbLogger` (``log_image``) and :class:`TensorBoardLogger` (``add_image``) of the trainer.

    The prediction is taken from ``outputs`` when the validation step returns a ``[B, 1, H, W]`` tensor (or a dict
    with ``index``); otherwise (our module returns None) it is recomputed for that one batch with
    ``pl_module(images, pl_module.grids_for(dataset))`` under ``torch.no_grad``. Only rank zero does any of this.

    Args:
        every_n_epochs: draw at the end of validation of epochs ``n - 1, 2n - 1, ...`` (0-based).
        max_images: samples of the first batch drawn (stacked top to bottom in one picture).
    """

    def __init__(self, every_n_epochs: int = 1, max_images: int = 1) -> None:
        super().__init__()
        if every_n_epochs < 1 or max_images < 1:
            raise ValueError(f"every_n_epochs and max_images must be >= 1, got {every_n_epochs}, {max_images}")
        self.every_n_epochs = int(every_n_epochs)
        self.max_images = int(max_images)
        # One entry per validation dataloader of the current epoch: CPU tensors for drawing at the epoch's end.
        self._pending: dict[int, dict[str, Any]] = {}
        self._warned = False

    # -- when ------------------------------------------------------------------------------------------------

    def _active(self, trainer: L.Trainer) -> bool:
        if trainer.sanity_checking or not trainer.is_global_zero:
            return False
        return (trainer.current_epoch + 1) % self.every_n_epochs == 0

    # -- collect ---------------------------------------------------------------------------------------------

    def _prediction(self, pl_module: L.LightningModule, outputs: Any, batch: dict[str, Any], k: int) -> torch.Tensor | None:
        """[k, H, W] predicted inverse-depth index, from the step's outputs or recomputed."""
        if isinstance(outputs, dict):
            outputs = outputs.get("index", outputs.get("pred"))
        if isinstance(outputs, torch.Tensor) and outputs.dim() in (3, 4):
            pred = outputs[:k]
        elif hasattr(pl_module, "grids_for"):
            names = batch["dataset"]
            name = names if isinstance(names, str) else names[0]
            with torch.no_grad():
                pred = pl_module(batch["images"][:k], pl_module.grids_for(name))
        else:
            if not self._warned:
                log.warning("VisualizationCallback: the module returns no prediction and has no grids_for(); skipping")
                self._warned = True
            return None
        if pred.dim() == 4:
            pred = pred[:, 0]
        return pred.detach().float().cpu()

    def on_validation_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        if batch_idx != 0 or not self._active(trainer) or not isinstance(batch, dict) or "images" not in batch:
            return
        k = min(self.max_images, int(batch["images"].shape[0]))
        pred = self._prediction(pl_module, outputs, batch, k)
        if pred is None:
            return
        names = batch.get("dataset", f"val{dataloader_idx}")
        name = names if isinstance(names, str) else str(names[0])
        entry: dict[str, Any] = {"name": name, "images": batch["images"][:k].detach().float().cpu(), "pred": pred,
                                 "num_invdepth": int(getattr(pl_module, "num_invdepth", 0) or 0)}
        if "gt" in batch and "valid" in batch:
            entry["gt"] = batch["gt"][:k].detach().float().cpu()
            entry["valid"] = batch["valid"][:k].detach().bool().cpu()
        self._pending[dataloader_idx] = entry

    # -- draw ------------------------------------------------------------------------------------------------

    @staticmethod
    def figure(entry: dict[str, Any]) -> np.ndarray:
        """[H', W', 3] uint8 RGB picture of one collected batch (see the class docstring)."""
        pred = entry["pred"].numpy()
        n = entry["num_invdepth"]
        # The index is linear in inverse depth (from ~0): colour it against N - 1 so every epoch uses one scale.
        top = float(n - 1) if n > 1 else float(np.nanmax(pred)) if np.isfinite(pred).any() else 1.0
        rows = []
        for i in range(pred.shape[0]):
            rgb, fov = normalized_to_uint8(entry["images"][i])
            panels = [colorize_invdepth(pred[i], top)]
            if "valid" in entry and bool(entry["valid"][i].any()):
                gt = entry["gt"][i].numpy()
                valid = entry["valid"][i].numpy()
                panels.append(colorize_invdepth(np.where(valid, gt, np.nan), top))
                panels.append(error_map(pred[i], gt, valid, max_error=10))
            rows.append(compose_figure(fisheye_montage(rgb, fov), panels))
        width = max(r.shape[1] for r in rows)
        rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows]
        return np.concatenate(rows, axis=0)

    @staticmethod
    def output_dir(trainer: L.Trainer) -> Path:
        """``<default_root_dir>/vis`` (Lightning's default root is the working directory; our configs set it to
        the run folder)."""
        root = getattr(trainer, "default_root_dir", None) or getattr(trainer, "log_dir", None) or os.getcwd()
        return Path(root) / "vis"

    @rank_zero_only
    def _emit(self, trainer: L.Trainer) -> None:
        epoch = trainer.current_epoch
        for idx in sorted(self._pending):
            entry = self._pending[idx]
            image = self.figure(entry)
            name = entry["name"]
            path = self.output_dir(trainer) / f"epoch{epoch:03d}_{name}.png"
            write_image(path, image)
            key = f"val/vis/{name}"
            for logger in trainer.loggers:
                if isinstance(logger, WandbLogger):
                    logger.log_image(key=key, images=[image], step=trainer.global_step, caption=[f"epoch {epoch}"])
                elif isinstance(logger, TensorBoardLogger):
                    logger.experiment.add_image(key, image, global_step=trainer.global_step, dataformats="HWC")

    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        try:
            if self._pending and self._active(trainer):
                self._emit(trainer)
        finally:
            self._pending.clear()


class JobRequeued(SystemExit):
    """Raised once the run saved ``checkpoints/requeue.ckpt`` and SLURM accepted ``scontrol requeue``: the process
    ends here (exit status 0), before a test or a ``metrics.json``, and the requeued job continues the run.

    A ``SystemExit``: submitit records no result for it, so the submitting side sees the job as still queued (not
    as failed), and nothing after the requeue talks to a logger whose service SLURM's SIGTERM may have stopped."""


class RequeueFailed(SystemExit):
    """Raised when the job could not be requeued after its save: the run stops with this message (exit status 1)
    instead of going on to test and write ``metrics.json``, which would make a part-trained run look finished."""


def _last_step(trainer: L.Trainer) -> bool:
    """Whether the batch that just ended is the training's last (its step or epoch budget)."""
    if trainer.max_steps not in (None, -1) and trainer.global_step >= trainer.max_steps:
        return True
    epochs = trainer.max_epochs if trainer.max_epochs not in (None, -1) else None
    last_batch = trainer.fit_loop.epoch_loop.batch_progress.is_last_batch
    return bool(last_batch and epochs is not None and trainer.current_epoch + 1 >= epochs)


class RequeueOnSignal(L.Callback):
    """Preemption under SLURM: on ``signum`` (``sbatch --signal=USR1@<s>``) save ``checkpoints/requeue.ckpt`` at the
    end of the batch in progress, requeue the job (``scontrol requeue <job id>``, rank zero) and end the process
    (:class:`JobRequeued`; :class:`RequeueFailed` when ``scontrol`` refuses).

    Lightning's own SLURM handler saves inside the signal handler, at whatever point of a step the signal lands
    (between the update and the step counters, for instance), so a resume could repeat or skip that step. Here the
    batch in progress ends as any other (its log row written and the loggers flushed), the loop stops there, and
    the save comes before any epoch-end hook (a checkpoint callback's epoch save would mark the epoch done): the
    update, the counters, the logs and the loader's position agree. Under DDP the ranks decide together at every
    batch end (one all-reduce of a flag), so that all of them save the same step. A signal on the batch that ends
    the training anyway (its last step) lets the run finish.
    """

    def __init__(self, signum: signal.Signals = signal.SIGUSR1) -> None:
        super().__init__()
        self.signum = signum
        self._received = False
        self._requeue = False
        self._previous: Any = None

    def _handler(self, signum: int, frame: Any) -> None:
        self._received = True

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if stage == "fit":
            self._previous = signal.signal(self.signum, self._handler)

    def teardown(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if stage == "fit" and self._previous is not None:
            signal.signal(self.signum, self._previous)
            self._previous = None

    def on_train_batch_end(self, trainer: L.Trainer, *_: Any) -> None:
        if not trainer.strategy.reduce_boolean_decision(self._received, all=False):
            return
        self._received = False
        if _last_step(trainer):
            log.info("received %s on the last training step: the run finishes", self.signum.name)
            return
        log.info("received %s: the run stops after this step, saves checkpoints/requeue.ckpt and requeues the job",
                 self.signum.name)
        self._requeue = True
        trainer.should_stop = True  # the loop logs this step and flushes the loggers before it stops

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not self._requeue:
            return
        self._requeue = False
        run_dir = Path(trainer.default_root_dir)
        # The epoch-end hooks run with the epoch counted as processed. Cut short, the epoch is not: a resume from
        # this save must go on with it. After its last batch the save is an epoch-end one, as the checkpoint
        # callback's.
        cut_short = 0 if trainer.fit_loop.epoch_loop.batch_progress.is_last_batch else 1
        progress = trainer.fit_loop.epoch_progress
        progress.current.processed -= cut_short
        progress.total.processed -= cut_short
        try:
            trainer.save_checkpoint(run_dir / "checkpoints" / "requeue.ckpt")
        finally:
            progress.current.processed += cut_short
            progress.total.processed += cut_short
        if trainer.is_global_zero:
            array = os.environ.get("SLURM_ARRAY_JOB_ID")
            job = f"{array}_{os.environ['SLURM_ARRAY_TASK_ID']}" if array else os.environ.get("SLURM_JOB_ID", "")
            result = subprocess.call(["scontrol", "requeue", job]) if job else None
            if result != 0:
                reason = f"exit status {result}" if job else "no SLURM_JOB_ID"
                raise RequeueFailed(f"romni-train: error: scontrol requeue {job or '(no job id)'} failed ({reason}): "
                                    f"the run stopped at step {trainer.global_step} after saving "
                                    f"checkpoints/requeue.ckpt, untested; continue it with "
                                    f"romni-train resume={run_dir}")
            log.info("job %s requeued at step %d: it continues in %s", job, trainer.global_step, run_dir)
        raise JobRequeued(0)
