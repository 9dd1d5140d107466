"""Does precision='bf16' change the test metrics? fp32 vs bf16 (and the fp32 path with the fast convs off) of the
same weights on the synthetic test frames.

    python benchmarks/bf16_accuracy.py --weights WEIGHTS.pth [--preset omnithings] [--frames 48] [--cache-dir DIR]

WEIGHTS: an official-format checkpoint (``save_official_checkpoint``), e.g. a short ``romni-train profile=synthetic``
run converted with ``benchmarks/convert_ckpt.py``. Prints the metrics of each mode and the differences; the target
of issue 6 is |dMAE| <= 0.02 and |d>1| <= 0.2.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from romnistereo.data.datamodule import SyntheticDataModule
from romnistereo.metrics import OmniMVSMetrics
from romnistereo.model import build_model_from_checkpoint, fastconv


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", required=True)
    p.add_argument("--preset", default="omnithings")
    p.add_argument("--frames", type=int, default=48, help="frames of the synthetic preset (its test split is used)")
    p.add_argument("--max-test-frames", type=int, default=None)
    p.add_argument("--cache-dir", default=None)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    dm = SyntheticDataModule(train_sets=[args.preset], test_sets=[args.preset], frames=args.frames,
                             equirect_size=(64, 256), num_invdepth=64, cache_dir=args.cache_dir, augment=False,
                             max_test_frames=args.max_test_frames, num_workers=0)
    dm.setup("test")
    grids = dm.sweep_grids()[args.preset]
    loader = dm.test_dataloader()[0]
    results = {}
    for mode in ("fp32", "fp32_exact_convs", "bf16"):
        model = build_model_from_checkpoint(args.weights, num_invdepth=64,
                                            precision="bf16" if mode == "bf16" else "fp32").eval()
        fastconv.set_fast_conv(mode != "fp32_exact_convs")
        metric = OmniMVSMetrics(64)
        start = time.perf_counter()
        with torch.no_grad():
            for batch in loader:
                pred = model(batch["images"], grids, 12, test_mode=True)
                metric.update(pred[:, 0], batch["gt"], batch["valid"])
        fastconv.set_fast_conv(True)
        results[mode] = {k: float(v) for k, v in metric.compute().items()}
        results[mode]["seconds_per_frame"] = (time.perf_counter() - start) / len(loader.dataset)
        print(mode, json.dumps(results[mode]))
    for mode in ("fp32_exact_convs", "bf16"):
        delta = {k: results[mode][k] - results["fp32"][k] for k in ("MAE", ">1", ">3", "RMS")}
        results[f"delta_{mode}"] = delta
        print(f"{mode} - fp32:", json.dumps(delta))
    results["frames"] = len(loader.dataset)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
