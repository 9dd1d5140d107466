"""The training step of a ``romni-train`` run at its own size: seconds a step (median and minimum over ``--steps``
after ``--warmup``), the losses (the same to every digit for every ``--recompute`` level), and with ``--profile N``
the N operators (per input shape) that take the most time. One process, the run's data and weights, the Lightning
module's own training step, gradient clipping and AdamW; nothing else of the trainer. BENCHMARKS.md, "Synthetic
ablation budget", has what this measured.

    python benchmarks/train_step.py RUN_DIR [--checkpoint last] [--steps 20] [--warmup 3] [--recompute none]
        [--backend auto] [--compile] [--threads 1] [--profile 20] [--cache-dir DIR]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import time
from pathlib import Path
from typing import Any

import torch
from omegaconf import OmegaConf
from torch.profiler import ProfilerActivity, profile

from romnistereo.apps.runs import load_run
from romnistereo.training.lineage import RUN_CONFIG
from romnistereo.accel.recompute import RECOMPUTE_LEVELS, recompute_level
from romnistereo.accel.recompute import recompute as set_recompute


def measure(run_dir: Path, checkpoint: str = "last", steps: int = 20, warmup: int = 3, recompute: str | None = None,
            backend: str = "auto", compile_net: bool = False, profile_rows: int = 0,
            cache_dir: str | None = None) -> dict[str, Any]:
    """Time ``steps`` training steps (forward, sequence loss, backward, gradient clipping at the run's value,
    AdamW at a small rate) on the run's first training batches, cycled; returns seconds per step, the losses and,
    with ``profile_rows``, the top operators' table of the timed steps."""
    if recompute is not None and recompute not in RECOMPUTE_LEVELS:
        raise ValueError(f"--recompute {recompute!r}: expected one of {', '.join(RECOMPUTE_LEVELS)}")
    module, datamodule = load_run(run_dir, checkpoint, cache_dir, "fit")
    module.backend = backend
    module.accelerate()
    module.train()
    if recompute is not None:
        set_recompute(module.net, recompute)
    if compile_net:
        module.net.compile()
    clip = OmegaConf.load(run_dir / RUN_CONFIG).trainer.get("gradient_clip_val")
    optimizer = torch.optim.AdamW(module.parameters(), lr=1e-5)
    loader = datamodule.train_dataloader()
    batches = [batch for batch, _ in zip(loader, range(4))]

    def step(index: int) -> float:
        loss = module.training_step(batches[index % len(batches)], index)
        loss.backward()
        if clip:
            torch.nn.utils.clip_grad_norm_(module.parameters(), float(clip))
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        return float(loss.detach())

    losses = [step(i) for i in range(warmup)]
    times: list[float] = []
    timed = profile(activities=[ProfilerActivity.CPU], record_shapes=True) if profile_rows else contextlib.nullcontext()
    with timed as prof:
        for i in range(warmup, warmup + steps):
            start = time.perf_counter()
            losses.append(step(i))
            times.append(time.perf_counter() - start)
    result: dict[str, Any] = {
        "median_s": statistics.median(times), "min_s": min(times), "steps": steps, "threads": torch.get_num_threads(),
        "recompute": recompute_level(module.net), "backend": backend, "compiled": compile_net,
        "accelerations": list(module.accelerations), "losses": losses}
    if profile_rows:
        result["profile"] = prof.key_averages(group_by_input_shape=True).table(
            sort_by="self_cpu_time_total", row_limit=profile_rows, max_shapes_column_width=80)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--checkpoint", default="last", help="checkpoint file name without .ckpt (default: last)")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--recompute", choices=RECOMPUTE_LEVELS, default=None, help="default: the run's")
    parser.add_argument("--backend", choices=("auto", "reference"), default="auto")
    parser.add_argument("--compile", action="store_true", help="torch.compile the network (inductor)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--profile", type=int, default=0, metavar="N", help="print the N costliest operators")
    parser.add_argument("--cache-dir", default=None, help="paths.cache_dir, where the run's synthetic data is")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    result = measure(args.run_dir, args.checkpoint, args.steps, args.warmup, args.recompute, args.backend,
                     args.compile, args.profile, args.cache_dir)
    table = result.pop("profile", None)
    print(json.dumps(result, indent=2))
    if table:
        print(table)


if __name__ == "__main__":
    main()
