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
from pathlib import Path
from typing import Any

import hydra
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from romnistereo.apps.common import config_path, guard_outputs, load_from_config, register_resolvers, report_errors
from romnistereo.atomic import write_text
from romnistereo.data.omnimvs import OmniMVSDataset
from romnistereo.inference import InferenceError, InferenceSpec, evaluate, folder_dataset
from romnistereo.metrics import metrics_table

log = logging.getLogger(__name__)

METRICS_FILE = "metrics.json"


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
