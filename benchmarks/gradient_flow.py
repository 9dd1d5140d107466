"""Where a run's gradient stops: per-component gradient norms and the ConvGRU's gate pre-activations of a
``romni-train`` run's checkpoint, on a few of its own training batches.

A run that stays at the constant predictor's error with a healthy depth head but gradient norms of ~1e-6 into the
ConvGRU and everything before it has saturated the GRU's gates (mean |pre-activation| far above ~5: sigmoid and
tanh pass no gradient). BENCHMARKS.md, "Synthetic ablation budget", has what this measured.

    python benchmarks/gradient_flow.py RUN_DIR [--checkpoint last] [--batches 4] [--cache-dir DIR]
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import torch

from romnistereo.apps.runs import load_run

GATES = ("convz", "convr", "convq")


def component(name: str) -> str:
    """``net.update_block.gru.convz.weight`` -> ``update_block.gru``."""
    return ".".join(name.split(".")[1:3])


def measure(run_dir: Path, checkpoint: str, batches: int, cache_dir: str | None) -> dict[str, dict[str, float]]:
    """Gradient L2 norm per component (summed over ``batches`` batches' gradients, one backward each) and mean
    |pre-activation| of each ConvGRU gate (over every iteration of the batches)."""
    module, datamodule = load_run(run_dir, checkpoint, cache_dir, "fit")
    module.train()

    gates: dict[str, list[float]] = defaultdict(list)
    gru = module.net.update_block.gru
    for name in GATES:
        getattr(gru, name).register_forward_hook(
            lambda _m, _i, out, name=name: gates[name].append(float(out.detach().abs().mean())))
    squares: dict[str, float] = defaultdict(float)
    loader = iter(datamodule.train_dataloader())
    for index in range(batches):
        module.zero_grad()
        out = module.training_step(next(loader), index)
        (out["loss"] if isinstance(out, dict) else out).backward()
        for name, p in module.named_parameters():
            if p.grad is not None:
                squares[component(name)] += float(p.grad.square().sum())
    return {"grad_norm": {k: v**0.5 for k, v in squares.items()},
            "gate_mean_abs_preactivation": {k: sum(v) / len(v) for k, v in gates.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--checkpoint", default="last", help="checkpoint file name without .ckpt (default: last)")
    parser.add_argument("--batches", type=int, default=4)
    parser.add_argument("--cache-dir", default=None, help="paths.cache_dir, where the run's synthetic data is")
    args = parser.parse_args()
    torch.manual_seed(0)
    print(json.dumps(measure(args.run_dir, args.checkpoint, args.batches, args.cache_dir), indent=2))


if __name__ == "__main__":
    main()
