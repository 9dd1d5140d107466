"""Run folders and their checkpoints; pretrain -> finetune: initialise a run from another run's weights and record
where they came from."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

import torch
import yaml
from torch import nn

from romnistereo.model.official import CheckpointMismatchError, load_official_weights, load_state_dict_checked

#: The resolved config every run saves beside its checkpoints.
RUN_CONFIG = "config.yaml"


class RunFolderError(FileNotFoundError):
    """A run folder or checkpoint that cannot be used as asked; the message names it and what to do."""


def resolve_checkpoint(path: str | os.PathLike, prefer: tuple[str, ...] = ("last.ckpt",)) -> Path:
    """A checkpoint file from a checkpoint path or a run folder (``<run>/checkpoints/last.ckpt``).

    Raises:
        RunFolderError: nothing usable there (never a silent fresh start).
    """
    p = Path(path).expanduser()
    if p.is_file():
        return p.resolve()
    if p.is_dir():
        for folder in (p / "checkpoints", p):
            for name in prefer:
                if (folder / name).is_file():
                    return (folder / name).resolve()
        raise RunFolderError(f"{p}: no checkpoint found (looked for checkpoints/{prefer[0]}); nothing to resume from")
    raise RunFolderError(f"{p}: no such run folder or checkpoint file")


def checkpoint_step(path: Path) -> int:
    """The ``global_step`` a Lightning checkpoint was saved at (-1 for a file without one, e.g. an official .pth)."""
    try:
        # mmap: only the few bytes of the step are read, not the weights and optimizer state.
        ckpt = torch.load(path, map_location="cpu", weights_only=False, mmap=True)
    except Exception:  # noqa: BLE001 - a half-written or foreign file never wins
        return -1
    return int(ckpt.get("global_step", -1)) if isinstance(ckpt, dict) else -1


def newest_checkpoint(path: str | os.PathLike) -> Path:
    """The checkpoint a run resumes from: a checkpoint file as given, or the newest of a run folder.

    Newest by the saved global step (then by modification time), among ``<run>/checkpoints/*.ckpt`` and the
    ``hpc_ckpt_*.ckpt`` that Lightning's SLURM requeue writes into the run folder, so that ``last.ckpt``, the
    step and epoch checkpoints and a requeue's save compete on what they hold, not on their names.

    Raises:
        RunFolderError: nothing usable there (never a silent fresh start).
    """
    p = Path(path).expanduser()
    if p.is_file():
        return p.resolve()
    if not p.is_dir():
        raise RunFolderError(f"{p}: no such run folder or checkpoint file; resume=<run folder or .ckpt>")
    candidates = [*p.glob("checkpoints/*.ckpt"), *p.glob("hpc_ckpt_*.ckpt"), *p.glob("*.ckpt")]
    ranked = [(checkpoint_step(c), c.stat().st_mtime, c) for c in dict.fromkeys(candidates)]
    ranked = [r for r in ranked if r[0] >= 0]
    if not ranked:
        raise RunFolderError(f"{p}: no checkpoint found (looked for checkpoints/*.ckpt and hpc_ckpt_*.ckpt); "
                             "nothing to resume from. Start a new run without resume=, or pass the run folder "
                             "of a run that saved a checkpoint")
    return max(ranked, key=lambda r: (r[0], r[1]))[2].resolve()


def run_dir_of(path: str | os.PathLike) -> Path:
    """The run folder of a run folder or of a checkpoint inside ``<run>/checkpoints/``."""
    p = Path(path).expanduser().resolve()
    if p.is_file():
        return p.parent.parent if p.parent.name == "checkpoints" else p.parent
    return p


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


def latest_finished_run(runs_dir: str | os.PathLike, task_name: str, seed: int | None = None) -> Path:
    """The newest run folder of ``task_name`` under ``runs_dir`` that finished (has metrics.json and last.ckpt);
    with ``seed``, the newest of those whose ``config.yaml`` has that seed.

    Sweeps use it so that a finetune job finds its pretrain parent without hand-editing (``latest:<task_name>``,
    ``latest:<task_name>:seed=<n>``).
    """
    base = Path(runs_dir).expanduser() / task_name
    candidates = [p.parent.parent for p in base.glob("**/checkpoints/last.ckpt") if (p.parent.parent / "metrics.json").is_file()]
    if seed is not None:
        candidates = [p for p in candidates if _run_seed(p) == seed]
    if not candidates:
        which = f"'{task_name}' run" + ("" if seed is None else f" with seed={seed}")
        raise RunFolderError(
            f"{base}: no finished {which} (a folder with checkpoints/last.ckpt and metrics.json); "
            f"run that stage first or pass init_from=<checkpoint or run folder>"
        )
    return max(candidates, key=lambda p: (p / "metrics.json").stat().st_mtime)


def _run_seed(run_dir: Path) -> int | None:
    config = run_dir / RUN_CONFIG
    if not config.is_file():
        return None
    seed = (yaml.safe_load(config.read_text()) or {}).get("seed")
    return int(seed) if seed is not None else None


def resolve_init_source(source: str, runs_dir: str | os.PathLike) -> Path:
    """``latest:<task>`` / ``latest:<task>:seed=<n>`` -> that task's newest finished run folder (of that seed);
    anything else is a path."""
    text = str(source)
    if text.startswith("latest:"):
        task, _, option = text.split(":", 1)[1].partition(":")
        if not option:
            return latest_finished_run(runs_dir, task)
        key, _, value = option.partition("=")
        if key != "seed" or not value.strip().lstrip("-").isdigit():
            raise RunFolderError(f"init_from={text}: expected latest:<task> or latest:<task>:seed=<whole number>")
        return latest_finished_run(runs_dir, task, seed=int(value))
    return Path(text).expanduser()
