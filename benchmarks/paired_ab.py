"""Paired in-process A/B of our accelerations: the paper-size C = 4 training step (or inference) with one switch
on and off, alternated in one process and interleaved with the official step, so that both halves of a pair see
the same phase of the machine (separate processes see different phases: BENCHMARKS.md, Method).

    python benchmarks/paired_ab.py --reference-repo PATH [--switch backend] [--kind train] [--rounds 8]

--switch: ``backend`` (every acceleration: ``accelerate(model, 'auto')`` vs ``'reference'``), one acceleration by
its name (e.g. ``update.fast_conv``: its modules switched back to the reference component when off), or
``smallconv`` (the extractor's 4-channel C kernels). Prints each round and the medians: on, off, the official, the
per-pair ratio off / on, and the official's speed-up over each. Without --reference-repo the official step is left
out.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

# Passive OpenMP waiting before torch starts its thread pool: spinning OpenMP workers take the cores NNPACK needs.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402
from torch import nn  # noqa: E402

from romnistereo.accel import accelerate, registered, smallconv  # noqa: E402
from romnistereo.benchmarking.cases import write_weights  # noqa: E402
from romnistereo.benchmarking.worker import Runner  # noqa: E402

SWITCHES = ("backend", "smallconv", *(acc.name for acc in registered()))


def _switch(name: str, model: nn.Module, device: torch.device) -> Callable[[bool], None]:
    """Turns ``name`` on or off in ``model`` (an accelerated network)."""
    if name == "backend":

        def every(on: bool) -> None:
            accelerate(model, "auto" if on else "reference", device)

        return every
    if name == "smallconv":
        supports = smallconv.supports

        def small(on: bool) -> None:
            # The extractor asks smallconv.supports() for each layer: refusing every layer leaves it on oneDNN.
            smallconv.supports = supports if on else (lambda x, conv: False)

        return small
    acc = next(a for a in registered() if a.name == name)
    modules = [m for m in model.modules() if type(m) is acc.replacement]
    if not modules:
        raise SystemExit(f"--switch {name}: not applied to this network here")

    def one(on: bool) -> None:
        for m in modules:
            m.__class__ = acc.replacement if on else acc.target

    return one


def _timed(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--reference-repo", default=None, help="a checkout of HalleyJiang/RomniStereo")
    p.add_argument("--switch", choices=SWITCHES, default="backend")
    p.add_argument("--kind", choices=("train", "infer"), default="train")
    p.add_argument("--rounds", type=int, default=8)
    p.add_argument("--weights", default=None, help="official-format C = 4 weights (default: seeded random)")
    p.add_argument("--cache-dir", default=None, help="sweep-grid cache (default: a temporary folder)")
    args = p.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        spec = {"size": "paper", "case": "train_step_C4" if args.kind == "train" else "infer_C4",
                "cache_dir": args.cache_dir or tmp, "weights_path": str(Path(tmp) / "w4.pth"),
                "reference_repo": args.reference_repo, "backend": "auto"}
        write_weights(spec["weights_path"], 4, 192, args.weights, 0)
        runner = Runner(spec)
        ours = runner.ours()
        run = runner.fn(ours, False)
        ref = runner.fn(runner.official(), True) if args.reference_repo else None
        switch = _switch(args.switch, ours, runner.device)
        for on in (True, False):  # warm-up of both
            switch(on)
            run()
        if ref is not None:
            ref()
        times: dict[str, list[float]] = {"on": [], "off": [], "official": []}
        try:
            for i in range(args.rounds):
                for on in ((True, False) if i % 2 == 0 else (False, True)):
                    switch(on)
                    times["on" if on else "off"].append(_timed(run))
                if ref is not None:
                    times["official"].append(_timed(ref))
                print(f"round {i}: " + "  ".join(f"{k} {v[-1]:.3f} s" for k, v in times.items() if v), flush=True)
        finally:
            switch(True)
    med = {k: statistics.median(v) for k, v in times.items() if v}
    pairs = statistics.median(off / on for on, off in zip(times["on"], times["off"], strict=True))
    line = (f"{args.switch} {args.kind}, {torch.get_num_threads()} threads, medians: on {med['on']:.3f} s, "
            f"off {med['off']:.3f} s; per pair off / on {pairs:.3f}")
    if "official" in med:
        line += (f"; official {med['official']:.3f} s: {med['official'] / med['on']:.3f}x on, "
                 f"{med['official'] / med['off']:.3f}x off")
    print(line)


if __name__ == "__main__":
    main()
