"""The one precision key of a training run and what it sets: Lightning's ``trainer.precision`` and the model's own
autocast regions.

=============  ====================  ==========================================================================
``precision``  ``trainer.precision``  the model
=============  ====================  ==========================================================================
fp32           32-true                ``precision: fp32``, ``mixed_precision: false``: no autocast
bf16           bf16-mixed             ``precision: bf16``: bfloat16 autocast of its conv / matmul regions
fp16-mixed     16-mixed               ``mixed_precision: true``: CUDA fp16 autocast of the official regions; the
                                      trainer's GradScaler scales the loss (the official training, CUDA only)
=============  ====================  ==========================================================================

Under a mixed ``trainer.precision`` the trainer runs :class:`RegionalMixedPrecision`: Lightning's gradient scaling
and precision bookkeeping without its whole-step autocast, so that the model autocasts once, in its own regions
(the sweep's sampling, the correlation and the recurrent estimate stay float32, as in the official code).
"""

from __future__ import annotations

import contextlib
from typing import Any

import torch
from lightning.pytorch.plugins.precision import MixedPrecision
from omegaconf import DictConfig, open_dict

from romnistereo.geometry import ConfigError

#: ``precision`` -> (``trainer.precision``, ``model.precision``, ``model.mixed_precision``).
PRECISION_MAP: dict[str, tuple[str, str, bool]] = {
    "fp32": ("32-true", "fp32", False),
    "bf16": ("bf16-mixed", "bf16", False),
    "fp16-mixed": ("16-mixed", "fp32", True),
}
#: What the official training ran (fp16 autocast with a gradient scaler, CUDA).
OFFICIAL_PRECISION = "fp16-mixed"


class PrecisionError(ConfigError):
    """A precision setting that cannot work; the message names the key and what to set."""


class RegionalMixedPrecision(MixedPrecision):
    """Lightning's mixed precision (``16-mixed`` with its GradScaler, or ``bf16-mixed``) whose forward passes run
    without Lightning's autocast: the model's own autocast regions decide what runs in half precision."""

    def forward_context(self) -> contextlib.AbstractContextManager:
        return contextlib.nullcontext()


def apply_precision(cfg: DictConfig, cuda_available: bool | None = None) -> str:
    """Set ``trainer.precision``, ``model.precision`` and ``model.mixed_precision`` from ``cfg.precision``.

    Returns the precision name. ``cuda_available`` defaults to ``torch.cuda.is_available()``.

    Raises:
        PrecisionError: an unknown ``precision``, a lower-level key set against it, or fp16-mixed without CUDA.
    """
    name = str(cfg.get("precision") or "fp32")
    if name not in PRECISION_MAP:
        raise PrecisionError(f"precision={name}: expected one of {', '.join(PRECISION_MAP)}")
    trainer_precision, model_precision, mixed = PRECISION_MAP[name]
    given_trainer = str(cfg.trainer.get("precision", "32-true"))
    if given_trainer not in ("32-true", "32", trainer_precision):
        want = next((k for k, v in PRECISION_MAP.items() if v[0] == given_trainer), None)
        hint = f"set precision={want} instead" if want else f"use precision={'|'.join(PRECISION_MAP)}"
        raise PrecisionError(f"trainer.precision={given_trainer} contradicts precision={name}: {hint} "
                             "(the one key that sets the trainer and the model)")
    given_model = (str(cfg.model.get("precision", "fp32")), bool(cfg.model.get("mixed_precision", False)))
    if given_model not in (("fp32", False), (model_precision, mixed)):
        want = "bf16" if given_model[0] == "bf16" else "fp16-mixed"
        raise PrecisionError(f"model.precision={given_model[0]} / model.mixed_precision={given_model[1]} "
                             f"contradict precision={name}: set precision={want} instead (it sets the trainer's "
                             "gradient scaling and the model's autocast together)")
    if name == "fp16-mixed":
        accelerator = str(cfg.trainer.get("accelerator", "auto"))
        has_cuda = torch.cuda.is_available() if cuda_available is None else cuda_available
        if accelerator == "cpu" or not has_cuda:
            raise PrecisionError("precision=fp16-mixed needs a CUDA device (trainer=gpu); on the CPU override "
                                 "precision=fp32 (or precision=bf16; the recipe records the deviation precision). "
                                 "fp16-mixed is the official training's, the default of experiment=pretrain|finetune")
    with open_dict(cfg):
        cfg.precision = name
        cfg.trainer.precision = trainer_precision
        cfg.model.precision = model_precision
        cfg.model.mixed_precision = mixed
    return name


def precision_plugin(trainer_precision: str, accelerator: str) -> Any | None:
    """The trainer's precision plugin for a mixed ``trainer.precision`` (None for ``32-true``)."""
    if trainer_precision not in ("16-mixed", "bf16-mixed"):
        return None
    device = "cpu" if accelerator == "cpu" else "cuda"
    scaler = torch.amp.GradScaler(device) if trainer_precision == "16-mixed" else None
    return RegionalMixedPrecision(trainer_precision, device, scaler)  # type: ignore[arg-type]
