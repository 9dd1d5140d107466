"""The LightningModule that trains, validates, tests and predicts with RomniStereo."""

from __future__ import annotations

import logging
import math
import platform
import random
import time
from collections.abc import Mapping, Sequence
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.utilities import rank_zero_warn
from omegaconf import DictConfig, OmegaConf
from torch import Tensor, nn

from romnistereo.accel import accelerate, refused_accelerations
from romnistereo.geometry import ConfigError
from romnistereo.metrics import OmniMVSMetrics
from romnistereo.model.loss import sequence_loss
from romnistereo.training.network import build_network
from romnistereo.training.recipe import LR_SCALING_RULES, scaled_lr

log = logging.getLogger(__name__)

METRIC_NAMES = (">1", ">3", ">5", "MAE", "RMS")


def describe_device(device: torch.device) -> str:
    """A human-readable name of the machine a timing was taken on (GPU model, or CPU and core count)."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"{cpu_model_name()}, {torch.get_num_threads()} threads"


def cpu_model_name() -> str:
    """The CPU's model name (from /proc/cpuinfo on Linux, else what ``platform`` knows)."""
    name = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            name = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), name)
    except OSError:
        pass
    return name


def constant_prediction(gt: Tensor, valid: Tensor) -> Tensor:
    """[B, H, W]: each frame's median valid GT inverse-depth index everywhere (0 for a frame without valid GT)."""
    out = torch.zeros_like(gt)
    for i in range(gt.shape[0]):
        values = gt[i][valid[i]]
        if values.numel():
            out[i] = values.median()
    return out


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _is_whole(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


#: ``module.<key>``: (is the value valid, what is expected).
_MODULE_KEYS: dict[str, tuple[Any, str]] = {
    "lr": (lambda v: _is_number(v) and v > 0, "a number > 0"),
    "weight_decay": (lambda v: _is_number(v) and v >= 0, "a number >= 0"),
    "eps": (lambda v: _is_number(v) and v > 0, "a number > 0"),
    "pct_start": (lambda v: _is_number(v) and 0 < v < 1, "a number between 0 and 1"),
    "schedule_steps": (lambda v: v is None or (_is_whole(v) and v > 0), "a whole number > 0, or null"),
    "loss_gamma": (lambda v: _is_number(v) and 0 < v <= 1, "a number in (0, 1]"),
    "train_iters": (lambda v: _is_whole(v) and v >= 1, "a whole number >= 1"),
    "eval_iters": (lambda v: _is_whole(v) and v >= 1, "a whole number >= 1"),
    "nonfinite_loss": (lambda v: v in ("raise", "skip"), "raise or skip"),
    "freeze_bn": (lambda v: isinstance(v, bool), "true or false"),
    "lr_scaling": (lambda v: v is None or v in LR_SCALING_RULES, f"null, {' or '.join(LR_SCALING_RULES)}"),
}


def check_module_config(module: Mapping[str, Any]) -> None:
    """Refuse a ``module.*`` setting that :class:`RomniStereoModule` cannot take, naming the key.

    Raises:
        ConfigError: an unknown key or a value of the wrong kind (``module.lr=abc``).
    """
    for key, value in module.items():
        if key not in _MODULE_KEYS:
            raise ConfigError(f"module.{key}: no such setting; the module takes {', '.join(_MODULE_KEYS)}")
        valid, expected = _MODULE_KEYS[key]
        if not valid(value):
            raise ConfigError(f"module.{key}={value!r}: expected {expected}")


def _warn_any_rank(message: str) -> None:
    # The rank whose loss was non-finite warns, whichever it is (rank_zero_warn would stay silent on the others).
    import warnings

    warnings.warn(message, stacklevel=2)


def rng_states() -> dict[str, Any]:
    """The process's random generators (Python, NumPy, torch CPU and, where present, every CUDA device), in
    types that ``torch.load(weights_only=True)`` reads."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    states: dict[str, Any] = {"python": random.getstate(), "torch": torch.get_rng_state(),
                              "numpy": {"kind": str(kind), "keys": torch.from_numpy(keys.astype(np.int64)),
                                        "pos": int(pos), "has_gauss": int(has_gauss), "gauss": float(gauss)}}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def set_rng_states(states: Mapping[str, Any]) -> None:
    """Restore what :func:`rng_states` returned."""
    random.setstate(states["python"])
    n = states["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    torch.set_rng_state(states["torch"])
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


class _SkipUpdate(Exception):
    """Raised between a step's backward pass and its update to drop that update (see ``training_step``)."""


class NonFiniteLossError(FloatingPointError):
    """A training loss that is NaN or inf; the message names the step and the frames."""


class RomniStereoModule(L.LightningModule):
    """Hosts a :class:`romnistereo.model.RomniStereo` built from its Hydra config.

    The network config is kept in the checkpoint's hyper-parameters, so ``load_from_checkpoint`` (and
    ``romni-eval``) rebuild the same architecture without the original config files.

    The sweep grids are not parameters: they come from the DataModule (one set per calibration, keyed by dataset
    name, see ``sweep_grids()``) and are moved to the module's device on first use.

    Args:
        net: the network's config (``cfg.model``), instantiated here; its key ``backend`` ('auto', the default, or
            'reference') chooses the accelerations (:func:`romnistereo.accel.accelerate`), applied once the device is
            known (at the start of fitting, validating, testing or predicting) and listed in ``accelerations``.
        lr, weight_decay, eps: AdamW settings (paper: 5e-4, 1e-5, 1e-8).
        pct_start: one-cycle warm-up fraction (1 %, linear anneal, no momentum cycling, as the official code).
        schedule_steps: the one-cycle's length in optimiser steps; None = the run's own length (the official
            schedule). Longer than the run: the rate is still high when the run stops (short CPU budgets).
        loss_gamma: sequence-loss decay (0.9).
        train_iters, eval_iters: recurrent iterations in training and in validation/test/predict (12, 12).
        nonfinite_loss: 'raise' stops the run naming the step and frames; 'skip' drops that step's update (on every
            rank together; under fp16-mixed through the gradient scaler, which also halves its scale).
        freeze_bn: keep BatchNorm statistics fixed (the official ``--fix_bn``).
        lr_scaling: None: ``lr`` is the peak rate whatever the global batch; ``sqrt`` / ``linear``: ``lr`` is the
            paper's rate for one frame per step, and the peak is ``lr`` x sqrt(global batch) / x global batch
            (per-device batch x world size x gradient accumulation, as the trainer runs it).
        data_spec: what the network was trained on (``equirect_size``, ``num_invdepth``, ``phi_deg``,
            ``use_rgb``), kept in the checkpoint so that evaluation and prediction default to it.
    """

    def __init__(
        self,
        net: Mapping[str, Any] | DictConfig,
        lr: float = 5e-4,
        weight_decay: float = 1e-5,
        eps: float = 1e-8,
        pct_start: float = 0.01,
        schedule_steps: int | None = None,
        loss_gamma: float = 0.9,
        train_iters: int = 12,
        eval_iters: int = 12,
        nonfinite_loss: str = "raise",
        freeze_bn: bool = False,
        data_spec: Mapping[str, Any] | None = None,
        lr_scaling: str | None = None,
    ) -> None:
        super().__init__()
        check_module_config({"nonfinite_loss": nonfinite_loss, "lr_scaling": lr_scaling})
        net_cfg = OmegaConf.to_container(net, resolve=True) if isinstance(net, DictConfig) else dict(net)
        self.save_hyperparameters({"net": net_cfg, "lr": lr, "weight_decay": weight_decay, "eps": eps,
                                   "pct_start": pct_start, "schedule_steps": schedule_steps, "loss_gamma": loss_gamma,
                                   "train_iters": train_iters, "eval_iters": eval_iters, "nonfinite_loss": nonfinite_loss, "freeze_bn": freeze_bn,
                                   "data_spec": dict(data_spec or {}), "lr_scaling": lr_scaling})
        self.net, self.backend = build_network(net_cfg)
        #: The accelerations applied to the network for the device it runs on (see ``backend``).
        self.accelerations: list[str] = []
        #: Those left off a component they were not written for, 'NAME at PATH: REASON' (a subclass, a hook).
        self.accelerations_skipped: list[str] = []
        self.num_invdepth = int(self.net.num_invdepth)
        self._grids: dict[str, Tensor] = {}
        self.val_metrics = nn.ModuleDict()
        self.test_metrics = nn.ModuleDict()
        # The constant predictor (each frame's median valid GT index everywhere): the floor a model must beat.
        self.test_baselines = nn.ModuleDict()
        self.val_names: list[str] = []
        self.test_names: list[str] = []

    # -- grids and data wiring -------------------------------------------------------------------------------

    def set_sweep_grids(self, grids: Mapping[str, Tensor]) -> None:
        """Register the sweep grids [4, h, w, n, 2] of each dataset (by name)."""
        self._grids = dict(grids)

    def grids_for(self, name: str) -> Tensor:
        if name not in self._grids:
            raise KeyError(f"no sweep grids for dataset {name!r}; known: {sorted(self._grids)}")
        grids = self._grids[name]
        if grids.device != self.device:
            grids = grids.to(self.device)
            self._grids[name] = grids
        return grids

    def setup(self, stage: str) -> None:
        dm = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        if dm is None:
            return
        self.set_sweep_grids(dm.sweep_grids())
        describe = getattr(dm, "val_description", None)
        if stage == "fit" and describe is not None and self.trainer.is_global_zero:
            log.info("%s", describe())
        self.val_names = list(dm.val_names)
        self.test_names = list(dm.test_names)
        for names, store in ((self.val_names, self.val_metrics), (self.test_names, self.test_metrics),
                             (self.test_names, self.test_baselines)):
            for name in names:
                if name not in store:
                    store[name] = OmniMVSMetrics(self.num_invdepth)

    def accelerate(self) -> list[str]:
        """Apply the backend's accelerations for the module's current device; returns their names."""
        self.accelerations = accelerate(self.net, self.backend, self.device)
        self.accelerations_skipped = refused_accelerations(self.net, self.backend, self.device)
        return self.accelerations

    def on_fit_start(self) -> None:
        self.accelerate()

    def on_validation_start(self) -> None:
        self.accelerate()

    def on_test_start(self) -> None:
        self.accelerate()

    def on_predict_start(self) -> None:
        self.accelerate()

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # Lightning keeps no random state in its checkpoints: a resumed run draws on as the killed one would have.
        checkpoint["rng_states"] = rng_states()

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        self._restored_rng = checkpoint.get("rng_states")

    def on_train_start(self) -> None:
        # Restored here, after the loaders' workers took their seeds, as they had in the run that saved. The saved
        # states are rank zero's, so only a single-process run takes them.
        states = getattr(self, "_restored_rng", None)
        if states is not None and self._world_size() == 1:
            set_rng_states(states)
        self._restored_rng = None

    def on_train_epoch_start(self) -> None:
        if self.hparams.freeze_bn:
            self.net.freeze_bn()

    def _forward_grouped(self, images: Tensor, datasets: list[str], iters: int, test_mode: bool) -> Any:
        """Run the network, one call per sweep-grid set when a batch mixes datasets with different rigs.
        ``datasets`` names each sample's grids (the batch's ``grids``)."""
        names = list(dict.fromkeys(datasets))
        if len(names) == 1:
            return self.net(images, self.grids_for(names[0]), iters=iters, test_mode=test_mode)
        order: list[int] = []
        outputs: list[Any] = []
        for name in names:
            idx = [i for i, d in enumerate(datasets) if d == name]
            order += idx
            outputs.append(self.net(images[idx], self.grids_for(name), iters=iters, test_mode=test_mode))
        inverse = torch.argsort(torch.tensor(order, device=images.device))
        if test_mode:
            return torch.cat(outputs)[inverse]
        return [torch.cat([o[i] for o in outputs])[inverse] for i in range(len(outputs[0]))]

    @staticmethod
    def _names(value: str | Sequence[str]) -> list[str]:
        return [value] if isinstance(value, str) else list(value)

    @classmethod
    def _datasets(cls, batch: Mapping[str, Any]) -> list[str]:
        return cls._names(batch["dataset"])

    @classmethod
    def _grids_names(cls, batch: Mapping[str, Any]) -> list[str]:
        """Whose sweep grids sweep each sample: its ``grids`` (``data.shared_grids``), else its own dataset's."""
        return cls._names(batch.get("grids", batch["dataset"]))

    # -- steps -------------------------------------------------------------------------------------------------

    def forward(self, images: Tensor, grids: Tensor, iters: int | None = None) -> Tensor:
        """Test-mode prediction: [B, 1, H, W] inverse-depth index in 0..N-1."""
        return self.net(images, grids, iters=iters or self.hparams.eval_iters, test_mode=True)

    def training_step(self, batch: Mapping[str, Any], batch_idx: int) -> Tensor | None:
        preds = self._forward_grouped(batch["images"], self._grids_names(batch), self.hparams.train_iters, False)
        gt, valid = batch["gt"][:, None], batch["valid"][:, None]
        loss = sequence_loss(preds, gt, valid, gamma=self.hparams.loss_gamma)
        if not self._all_ranks_finite(loss):
            frames = [f"{d}/{int(f):05d}" for d, f in zip(self._datasets(batch), batch["frame"])]
            value = f"{float(loss.detach())}" if not torch.isfinite(loss) else "on another rank"
            message = f"non-finite training loss {value} at global step {self.global_step} on frames {frames}"
            if self.hparams.nonfinite_loss == "raise":
                raise NonFiniteLossError(message + "; set module.nonfinite_loss=skip to skip such steps")
            if self._world_size() == 1:
                rank_zero_warn(f"skipping the update: {message}")
            elif not torch.isfinite(loss):
                _warn_any_rank(f"skipping the update on every rank: {message}")
            if self._grad_scaler() is not None:
                # fp16-mixed: the skip goes through the gradient scaler, as a non-finite loss does in the official
                # training: non-finite gradients on every rank make GradScaler.step drop the update and update()
                # lower the scale, so that the scaler's per-step state (unscale_, step, update) stays consistent.
                return self._parameter_sum() * float("nan")
            if self._world_size() == 1:
                return None
            # Lightning refuses a None step under DDP: every rank back-propagates an exact zero (so the gradient
            # all-reduce completes) and on_before_optimizer_step drops the update on every rank.
            self._skip_update = True
            return self._parameter_sum() * 0.0
        bs = batch["images"].shape[0]
        self.log("train/loss", loss, prog_bar=True, batch_size=bs)
        with torch.no_grad():
            err = ((preds[-1] - gt).abs() * valid).sum() / valid.sum().clamp(min=1) / self.num_invdepth * 100
        self.log("train/MAE", err, batch_size=bs)
        return loss

    def _all_ranks_finite(self, loss: Tensor) -> bool:
        """Whether the loss is finite on every rank. Under DDP the ranks decide together (Lightning's
        ``reduce_boolean_decision``, one all-reduce): a rank that skipped alone would leave the others waiting in
        the gradient all-reduce until the process-group timeout."""
        finite = bool(torch.isfinite(loss.detach()).item())
        if self._world_size() > 1:
            return bool(self.trainer.strategy.reduce_boolean_decision(finite, all=True))
        return finite

    def _parameter_sum(self) -> Tensor:
        """The sum of every trainable parameter: a scalar whose backward pass reaches each of them."""
        return sum((p.sum() for p in self.parameters() if p.requires_grad), torch.zeros((), device=self.device))

    def _grad_scaler(self) -> torch.amp.GradScaler | None:
        """The trainer's gradient scaler (fp16-mixed), None without one or outside a trainer."""
        if self._trainer is None:
            return None
        return getattr(self.trainer.precision_plugin, "scaler", None)

    def on_before_optimizer_step(self, optimizer: torch.optim.Optimizer) -> None:
        if getattr(self, "_skip_update", False):
            self._skip_update = False
            raise _SkipUpdate

    def optimizer_step(self, *args: Any, **kwargs: Any) -> None:
        try:
            super().optimizer_step(*args, **kwargs)
        except _SkipUpdate:
            pass  # raised after the backward pass and before the update: the parameters stay as they were

    def _world_size(self) -> int:
        return self.trainer.world_size if self._trainer is not None else 1

    def _eval_step(self, batch: Mapping[str, Any], names: list[str], store: nn.ModuleDict, prefix: str,
                   dataloader_idx: int) -> Tensor:
        name = names[dataloader_idx]
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        start = time.perf_counter()
        pred = self._forward_grouped(batch["images"], self._grids_names(batch), self.hparams.eval_iters, True)
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        if prefix == "test":
            self._test_times.append((time.perf_counter() - start) / batch["images"].shape[0])
            self.test_baselines[name].update(constant_prediction(batch["gt"], batch["valid"]), batch["gt"],
                                             batch["valid"])
        metric = store[name]
        metric.update(pred[:, 0], batch["gt"], batch["valid"])
        return pred

    def validation_step(self, batch: Mapping[str, Any], batch_idx: int, dataloader_idx: int = 0) -> None:
        self._eval_step(batch, self.val_names, self.val_metrics, "val", dataloader_idx)

    def test_step(self, batch: Mapping[str, Any], batch_idx: int, dataloader_idx: int = 0) -> None:
        self._eval_step(batch, self.test_names, self.test_metrics, "test", dataloader_idx)

    def _log_epoch_metrics(self, names: list[str], store: nn.ModuleDict, prefix: str) -> dict[str, dict[str, float]]:
        results: dict[str, dict[str, float]] = {}
        for name in names:
            values = store[name].compute()
            results[name] = {k: float(v) for k, v in values.items()}
            self.log_dict({f"{prefix}/{name}/{k}": v for k, v in values.items()}, add_dataloader_idx=False,
                          sync_dist=False)
            store[name].reset()
        return results

    def on_validation_epoch_end(self) -> None:
        results = self._log_epoch_metrics(self.val_names, self.val_metrics, "val")
        if results:
            # One number for checkpoint selection and progress bars: the mean MAE over the validation sets.
            maes = [r["MAE"] for r in results.values() if not math.isnan(r["MAE"])]
            if maes:
                self.log("val/MAE", sum(maes) / len(maes), prog_bar=True)

    def on_test_epoch_start(self) -> None:
        self._test_times: list[float] = []

    def on_test_epoch_end(self) -> None:
        self.test_results = self._log_epoch_metrics(self.test_names, self.test_metrics, "test")
        self.test_baseline_results = self._log_epoch_metrics(self.test_names, self.test_baselines, "baseline")
        # Seconds per frame of the network's forward pass (after the first batch, which warms up).
        times = sorted(self._test_times[1:] or self._test_times)
        self.test_timing = {
            "seconds_per_frame_median": times[len(times) // 2] if times else float("nan"),
            "frames_timed": len(times),
            "device": describe_device(self.device),
            "iters": int(self.hparams.eval_iters),
            "backend": self.backend,
            "accelerations": list(self.accelerations),
            "accelerations_skipped": list(self.accelerations_skipped),
            "threads": torch.get_num_threads(),
        }

    def predict_step(self, batch: Mapping[str, Any], batch_idx: int, dataloader_idx: int = 0) -> dict[str, Any]:
        pred = self._forward_grouped(batch["images"], self._grids_names(batch), self.hparams.eval_iters, True)
        return {"index": pred[:, 0], "frame": batch["frame"], "dataset": batch["dataset"]}

    # -- optimisation ----------------------------------------------------------------------------------------

    def global_batch(self) -> int:
        """Frames per optimiser step: per-device batch x world size x ``accumulate_grad_batches``."""
        per_device = int(getattr(self.trainer.datamodule, "batch_size", None) or 1)
        return per_device * int(self.trainer.world_size) * int(self.trainer.accumulate_grad_batches)

    def peak_lr(self) -> float:
        """The one-cycle's peak rate: ``lr``, scaled to the global batch under ``lr_scaling``."""
        return scaled_lr(self.hparams.lr, self.hparams.get("lr_scaling"), self.global_batch())

    def configure_optimizers(self) -> dict[str, Any]:
        peak = self.peak_lr()
        opt = torch.optim.AdamW(self.parameters(), lr=peak, weight_decay=self.hparams.weight_decay,
                                eps=self.hparams.eps)
        # The official schedule runs 100 steps past the last one so the rate never reaches exactly 0.
        steps = self.hparams.get("schedule_steps")
        total = int(steps if steps is not None else self.trainer.estimated_stepping_batches) + 100
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, peak, total, pct_start=self.hparams.pct_start,
                                                    cycle_momentum=False, anneal_strategy="linear")
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}
