"""Pretrain -> finetune: initialise a run from another run's weights and record where they came from."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

import torch
import yaml
from torch import nn

from romnistereo.apps.common import resolve_checkpoint, run_dir_of
from romnistereo.model.official import CheckpointMismatchError, load_official_weights, load_state_dict_checked

#: The resolved config every run saves beside its checkpoints.
RUN_CONFIG = "config.yaml"


def sha256_of(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def read_lightning_state(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The network's weights (keys without the ``net.`` prefix) and hyper-parameters of one of our checkpoints."""
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise CheckpointMismatchError(f"{path}: not a Lightning checkpoint of romnistereo (no 'state_dict')")
    state = {k[len("net."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("net.")}
    return state, dict(ckpt.get("hyper_parameters") or {})


def load_net_weights(net: nn.Module, checkpoint: Path) -> None:
    """Load weights only from ``checkpoint`` (ours ``.ckpt`` or an official ``.pth``) into ``net``, strictly."""
    if checkpoint.suffix == ".pth":
        load_official_weights(net, checkpoint)  # type: ignore[arg-type]
        return
    state, _ = read_lightning_state(checkpoint)
    load_state_dict_checked(net, state, str(checkpoint))


def init_from(net: nn.Module, source: str | os.PathLike) -> dict[str, Any]:
    """Initialise ``net`` from a checkpoint or run folder; return the lineage record.

    The record holds the parent checkpoint's absolute path, its sha256 and, when the parent is one of our runs,
    the parent run's folder and saved config.
    """
    ckpt = resolve_checkpoint(source)
    load_net_weights(net, ckpt)
    parent_dir = run_dir_of(ckpt)
    record: dict[str, Any] = {"parent_checkpoint": str(ckpt), "parent_sha256": sha256_of(ckpt)}
    config_path = parent_dir / RUN_CONFIG
    if config_path.is_file():
        record["parent_run_dir"] = str(parent_dir)
        record["parent_config"] = yaml.safe_load(config_path.read_text())
    return record
