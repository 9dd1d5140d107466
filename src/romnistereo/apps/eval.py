"""``romni-eval``: the OmniMVS metrics of a checkpoint on every test set of a data config, or on a folder.

    romni-eval ckpt_path=CKPT data=NAME output_dir=OUT        # the test split of every data.test_sets
    romni-eval ckpt_path=CKPT input_dir=DIR output_dir=OUT     # every frame of DIR that has a GT file

Both write ``OUT/metrics.json`` = ``{dataset: {">1", ">3", ">5", "MAE", "RMS"}}`` (percent, the official
``evalError``) and print it as a table. The panorama size, N and phi follow the checkpoint unless
``data.equirect_size=[H,W]``, ``data.num_invdepth=N``, ``data.phi_deg=PHI`` are given; ``model.iters`` sets the
recurrent iterations. An existing ``OUT/metrics.json`` is kept unless ``overwrite=true``.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

import hydra
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from torch import nn
from torch.utils.data import DataLoader

from romnistereo.apps.common import config_path, register_resolvers
from romnistereo.atomic import write_text
from romnistereo.apps.inference import (
    InferenceError,
    InferenceSpec,
    config_frames,
    guard_outputs,
    load_from_config,
    num_loader_workers,
    options_for,
    report_errors,
)
from romnistereo.data.datamodule import collate
from romnistereo.data.omnimvs import DEFAULT_GT_FMT, OmniMVSDataset
from romnistereo.data.splits import format_frames
from romnistereo.formats import DataFileError
from romnistereo.geometry import load_rig
from romnistereo.metrics import OmniMVSMetrics, metrics_table

log = logging.getLogger(__name__)

METRICS_FILE = "metrics.json"


def folder_dataset(root: str | os.PathLike, spec: InferenceSpec) -> tuple[str, OmniMVSDataset]:
    """``(folder name, dataset)`` of every frame of an OmniMVS-layout folder that has a GT file.

    Raises:
        DataFileError: no such folder, or no frame with GT (the message names the GT folder looked in).
    """
    path = Path(root).expanduser()
    if not path.is_dir():
        raise DataFileError(f"{path}: input_dir is not a folder; pass a dataset folder holding config.yaml")
    if not (path / "config.yaml").is_file():
        raise DataFileError(f"{path / 'config.yaml'}: not found; input_dir must be an OmniMVS-layout folder")
    rig = load_rig(path)
    gt_fmt = str(rig.dataset.get("gt_depth_fmt", DEFAULT_GT_FMT))
    width = spec.equirect_size[1]
    frames = config_frames(path)
    with_gt = [f for f in frames if (path / (gt_fmt % (width, f))).is_file()]
    if not with_gt:
        present = sorted(p.name for p in path.glob("omnidepth_gt_*") if p.is_dir())
        hint = f" (found {', '.join(present)}: set data.equirect_size=[H,W] to match)" if present else ""
        raise DataFileError(
            f"{path}: no ground-truth file for any of its frames {format_frames(frames)} (looked for "
            f"{path / (gt_fmt % (width, frames[0] if frames else 0))} and the like){hint}; romni-eval needs GT, "
            "romni-predict runs without"
        )
    name = path.resolve().name
    return name, OmniMVSDataset(path, with_gt, options_for(spec, require_gt=True), name=name)


def config_datasets(cfg: DictConfig, spec: InferenceSpec) -> list[tuple[str, OmniMVSDataset]]:
    """The test split of every test set of ``cfg.data`` at the inference sweep (``data.*`` nulls filled in)."""
    data_cfg = OmegaConf.to_container(cfg.data, resolve=True)
    assert isinstance(data_cfg, dict)
    data_cfg.update(equirect_size=list(spec.equirect_size), num_invdepth=spec.num_invdepth, phi_deg=spec.phi_deg,
                    use_rgb=spec.use_rgb, augment=False)
    dm = instantiate(data_cfg)
    if not dm.test_names:
        raise InferenceError("the data config has no test sets (data.test_sets is empty)")
    make = getattr(dm, "make_dataset", None)
    if callable(make):
        # Only the test splits: building the train / validation splits would need (and check) their files too.
        if hasattr(dm, "prepare_data"):
            dm.prepare_data()
        sets = [make(name, "test") for name in dm.test_names]
    else:
        dm.setup("test")
        sets = list(dm.datasets("test"))
    return [(ds.name, ds) for ds in sets]


@torch.no_grad()
def evaluate(
    net: nn.Module, dataset: OmniMVSDataset, spec: InferenceSpec, cache_dir: str | os.PathLike | None,
    batch_size: int = 1, num_workers: int | None = 0,
) -> dict[str, float]:
    """The OmniMVS metrics of ``net`` over every frame of ``dataset`` (percent; see :class:`OmniMVSMetrics`)."""
    device = next(net.parameters()).device
    grids = dataset.sweep_grids(cache_dir).to(device)
    metric = OmniMVSMetrics(spec.num_invdepth)
    workers = num_loader_workers(num_workers)
    loader = DataLoader(dataset, batch_size=max(1, int(batch_size)), shuffle=False, num_workers=workers,
                        collate_fn=collate, pin_memory=device.type == "cuda")
    for i, batch in enumerate(loader):
        pred = net(batch["images"].to(device, non_blocking=True), grids, iters=spec.iters, test_mode=True)
        metric.update(pred[:, 0].cpu(), batch["gt"], batch["valid"])
        log.info("%s: %d / %d frames", dataset.name, min((i + 1) * loader.batch_size, len(dataset)), len(dataset))
    return {k: float(v) for k, v in metric.compute().items()}


def write_json(path: Path, payload: Any) -> None:
    """Write JSON atomically (a partial file never has the final name)."""
    write_text(path, json.dumps(payload, indent=2) + "\n")


def run(cfg: DictConfig) -> dict[str, dict[str, float]]:
    """Evaluate; write ``<output_dir>/metrics.json``; return ``{dataset: {metric: value}}``."""
    if OmegaConf.is_missing(cfg, "output_dir") or not cfg.get("output_dir"):
        raise InferenceError("output_dir is required: pass output_dir=<folder for metrics.json>")
    out_dir = Path(str(cfg.output_dir)).expanduser()
    metrics_path = out_dir / METRICS_FILE
    guard_outputs([metrics_path], bool(cfg.get("overwrite", False)))  # before any (slow) work
    net, spec = load_from_config(cfg)
    cache_dir = cfg.paths.cache_dir
    if cfg.get("input_dir"):
        sets = [folder_dataset(cfg.input_dir, spec)]
    else:
        sets = config_datasets(cfg, spec)
    results: dict[str, dict[str, float]] = {}
    for name, ds in sets:
        log.info("evaluating %s: %d frames", name, len(ds))
        results[name] = evaluate(net, ds, spec, cache_dir, cfg.get("batch_size", 1), cfg.get("num_workers"))
    write_json(metrics_path, results)
    print(metrics_table(results, title=f"metrics of {cfg.ckpt_path}"))
    print(f"metrics: {metrics_path}")
    return results


def main() -> None:
    """Console entry point (``romni-eval``)."""
    register_resolvers()
    task = report_errors("romni-eval")(run)
    hydra.main(version_base="1.3", config_path=config_path(), config_name="eval")(task)()


if __name__ == "__main__":
    main()
