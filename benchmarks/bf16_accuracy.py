"""Does precision='bf16' change the test metrics? fp32 vs bf16 (and the fp32 reference network, no accelerations:
``fp32_exact_convs``) of the same weights on synthetic test frames.

    python benchmarks/bf16_accuracy.py --weights WEIGHTS.pth [--preset omnithings] [--frames 48] [--cache-dir DIR]
    python benchmarks/bf16_accuracy.py --run RUN_DIR [--emulate-bf16] [--check-frames 2] [--json OUT.json]

WEIGHTS: an official-format checkpoint (``save_official_checkpoint``), evaluated on a synthetic preset at 64x256,
N = 64. RUN_DIR: a ``romni-train`` run folder (its ``checkpoints/last.ckpt`` and ``config.yaml``): the model and
its own test sets (the main job's synthetic default) as it was trained. Prints the metrics of each mode and the
differences against the bounds |dMAE| <= 0.02 and |d>1| <= 0.2.

``--emulate-bf16`` is for CPUs without bf16 units, where oneDNN emulates bf16 convs ~100x slower than fp32: the
bf16 mode's matrix products and convolutions (the ops autocast runs in bf16) are computed in fp32 from their bf16
operands and rounded to bf16, the rounding points of a bf16 kernel (bf16 operands, fp32 accumulation, bf16 result),
with another summation order. Every other op runs as in the bf16 mode. ``--check-frames K`` first runs the real bf16
mode on K frames and reports how far the emulation is from it, beside how far bf16 is from fp32.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf
from torch.utils._python_dispatch import TorchDispatchMode

from romnistereo.accel import accelerate
from romnistereo.data.datamodule import SyntheticDataModule
from romnistereo.metrics import OmniMVSMetrics
from romnistereo.model import RomniStereo, build_model_from_checkpoint
from romnistereo.training.network import build_network
from romnistereo.synth import PresetRenderer

#: How far bf16 may move the test metrics (MAE and >1, both in % of N) to count as accurate enough.
MAE_TARGET, GT1_TARGET = 0.02, 0.2

#: The products autocast runs in bf16 on CPU, as they reach the dispatcher.
_PRODUCTS = {torch.ops.aten.convolution.default, torch.ops.aten.mm.default, torch.ops.aten.bmm.default,
             torch.ops.aten.addmm.default, torch.ops.aten.baddbmm.default}


class EmulatedBF16Products(TorchDispatchMode):
    """Runs every bf16 product (conv, matmul) in fp32 on its bf16 operands and rounds the result to bf16."""

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # noqa: ANN001, ANN204
        kwargs = kwargs or {}
        if func in _PRODUCTS and any(isinstance(a, torch.Tensor) and a.dtype == torch.bfloat16 for a in args):
            up = [a.float() if isinstance(a, torch.Tensor) and a.dtype == torch.bfloat16 else a for a in args]
            return func(*up, **kwargs).to(torch.bfloat16)
        return func(*args, **kwargs)


@contextmanager
def _maybe(mode: TorchDispatchMode | None) -> Iterator[None]:
    if mode is None:
        yield
    else:
        with mode:
            yield


def _load_run(run_dir: Path) -> tuple[Any, dict[str, Any], Any]:
    """(Lightning checkpoint, the net's config, the run's data config) of a romni-train run folder."""
    ckpt_path, cfg_path = run_dir / "checkpoints" / "last.ckpt", run_dir / "config.yaml"
    for p in (ckpt_path, cfg_path):
        if not p.is_file():
            raise SystemExit(f"{p}: not found; --run takes a romni-train run folder with a finished checkpoint")
    ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    return ckpt, ckpt["hyper_parameters"]["net"], OmegaConf.load(cfg_path).data


def _run_model(ckpt: Any, net_cfg: Any, precision: str) -> RomniStereo:
    model, _ = build_network(net_cfg, precision=precision)
    model.load_state_dict({k[len("net."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("net.")})
    return model.eval()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--weights", help="an official-format checkpoint")
    src.add_argument("--run", type=Path, help="a romni-train run folder (model and test sets as trained)")
    p.add_argument("--preset", default="omnithings", help="with --weights: the synthetic preset")
    p.add_argument("--frames", type=int, default=48, help="with --weights: frames of the synthetic preset")
    p.add_argument("--max-test-frames", type=int, default=None, help="test frames per set (default: all)")
    p.add_argument("--cache-dir", default=None)
    p.add_argument("--emulate-bf16", action="store_true", help="bf16 products computed in fp32 and rounded")
    p.add_argument("--check-frames", type=int, default=0,
                   help="with --emulate-bf16: compare the emulation with the real bf16 mode on this many frames")
    p.add_argument("--json", default=None)
    args = p.parse_args()

    if args.run is not None:
        ckpt, net_cfg, data_cfg = _load_run(args.run)
        overrides = {"augment": False, "num_workers": 0}
        if args.max_test_frames is not None:
            overrides["max_test_frames"] = args.max_test_frames
        if args.cache_dir is not None:
            overrides["cache_dir"] = args.cache_dir
        dm = instantiate(data_cfg, **overrides)

        def build(precision: str, backend: str = "auto") -> RomniStereo:
            model = _run_model(ckpt, net_cfg, precision)
            accelerate(model, backend, "cpu")
            return model
    else:
        dm = SyntheticDataModule(train_sets=[args.preset], test_sets=[args.preset], frames=args.frames,
                                 equirect_size=(64, 256), num_invdepth=64, cache_dir=args.cache_dir, augment=False,
                                 max_test_frames=args.max_test_frames, num_workers=0, renderer=PresetRenderer())

        def build(precision: str, backend: str = "auto") -> RomniStereo:
            model = build_model_from_checkpoint(args.weights, num_invdepth=64, precision=precision).eval()
            accelerate(model, backend, "cpu")
            return model
    dm.setup("test")
    grids = dm.sweep_grids()
    loaders = dict(zip(dm.test_names, dm.test_dataloader(), strict=True))
    num_invdepth = build("fp32").num_invdepth

    def predict(model: RomniStereo, name: str, batch: dict[str, Any], mode: TorchDispatchMode | None) -> torch.Tensor:
        with torch.no_grad(), _maybe(mode):
            return model(batch["images"], grids[name], None, test_mode=True)

    modes = {"fp32": ("fp32", "auto", None), "fp32_exact_convs": ("fp32", "reference", None),
             "bf16": ("bf16", "auto", EmulatedBF16Products() if args.emulate_bf16 else None)}
    results: dict[str, Any] = {"source": str(args.run if args.run is not None else args.weights),
                               "emulated_bf16": bool(args.emulate_bf16)}

    if args.emulate_bf16 and args.check_frames > 0:
        # The emulation against the real (slow) bf16 mode on the first frames of the first set.
        name, loader = next(iter(loaders.items()))
        fp32, real = build("fp32"), build("bf16")
        check = {"frames": 0, "max_emulated_vs_real": 0.0, "max_bf16_vs_fp32": 0.0, "mean_emulated_vs_real": 0.0,
                 "mean_bf16_vs_fp32": 0.0}
        for batch in loader:
            if check["frames"] >= args.check_frames:
                break
            a, b, e = (predict(fp32, name, batch, None), predict(real, name, batch, None),
                       predict(real, name, batch, EmulatedBF16Products()))
            check["frames"] += 1
            for key, diff in (("emulated_vs_real", (e - b).abs()), ("bf16_vs_fp32", (b - a).abs())):
                check[f"max_{key}"] = max(check[f"max_{key}"], float(diff.max()))
                check[f"mean_{key}"] += float(diff.mean()) / args.check_frames
        results["emulation_check"] = check
        print("emulation check (inverse-depth index units):", json.dumps(check))

    for mode, (precision, backend, dispatch) in modes.items():
        model = build(precision, backend)
        per_set: dict[str, Any] = {}
        start, frames = time.perf_counter(), 0
        for name, loader in loaders.items():
            metric = OmniMVSMetrics(num_invdepth)
            for batch in loader:
                pred = predict(model, name, batch, dispatch)
                metric.update(pred[:, 0], batch["gt"], batch["valid"])
                frames += batch["images"].shape[0]
            per_set[name] = {k: float(v) for k, v in metric.compute().items()}
        per_set["seconds_per_frame"] = (time.perf_counter() - start) / max(frames, 1)
        results[mode] = per_set
        print(mode, json.dumps(per_set))
    for mode in ("fp32_exact_convs", "bf16"):
        results[f"delta_{mode}"] = {name: {k: results[mode][name][k] - results["fp32"][name][k]
                                           for k in ("MAE", ">1", ">3", "RMS")} for name in loaders}
        print(f"{mode} - fp32:", json.dumps(results[f"delta_{mode}"]))
    results["frames_per_set"] = {name: len(loader.dataset) for name, loader in loaders.items()}
    delta = results["delta_bf16"].values()
    results["within_target"] = all(abs(d["MAE"]) <= MAE_TARGET and abs(d[">1"]) <= GT1_TARGET for d in delta)
    print(f"bf16 within the target (|dMAE| <= {MAE_TARGET}, |d>1| <= {GT1_TARGET}) on every set:",
          results["within_target"])
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
