"""Paired in-process A/B of one of our fast paths: the paper-size C = 4 training step (or inference) with the path
on and off, alternated in one process and interleaved with the official step, so that both halves of a pair see
the same phase of the machine (BENCHMARKS.md: between processes timings vary by 10-40 %).

    python benchmarks/paired_ab.py --reference-repo PATH [--switch smallconv] [--kind train] [--rounds 8]

--switch: ``smallconv`` (the extractor's 4-channel C kernels), ``native`` (every C kernel), ``fastconv`` (Winograd,
the single-output head, the C kernels: ROMNI_FAST_CONV=0 when off). Prints each round and the medians: on, off,
the official, the per-pair ratio off / on, and the official's speed-up over each. Without --reference-repo the
official step is left out.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

# Passive OpenMP waiting before torch starts its thread pool (BENCHMARKS.md, session 7: A/Bs without it are invalid).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from romnistereo.apps import bench  # noqa: E402
from romnistereo.accel import fastconv, native, smallconv  # noqa: E402


def _switches() -> dict[str, Callable[[bool], None]]:
    supports = smallconv.supports

    def small(on: bool) -> None:
        # The extractor asks smallconv.supports() for each layer: refusing every layer leaves it on oneDNN.
        smallconv.supports = supports if on else (lambda x, conv: False)

    return {"smallconv": small, "native": native.set_native, "fastconv": fastconv.set_fast_conv}


def _timed(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--reference-repo", default=None, help="a checkout of HalleyJiang/RomniStereo")
    p.add_argument("--switch", choices=sorted(_switches()), default="smallconv")
    p.add_argument("--kind", choices=("train", "infer"), default="train")
    p.add_argument("--rounds", type=int, default=8)
    p.add_argument("--weights", default=None, help="official-format C = 4 weights (default: seeded random)")
    p.add_argument("--cache-dir", default=None, help="sweep-grid cache (default: a temporary folder)")
    args = p.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        spec = {"size": "paper", "case": "train_step_C4" if args.kind == "train" else "infer_C4",
                "cache_dir": args.cache_dir or tmp, "weights_path": str(Path(tmp) / "w4.pth"),
                "reference_repo": args.reference_repo}
        bench.write_weights(spec["weights_path"], 4, 192, args.weights, 0)
        runner = bench._Runner(spec)
        ours = runner.ours()
        run = runner.train_fn(ours, False) if args.kind == "train" else runner.infer_fn(ours, False)
        ref = None
        if args.reference_repo:
            net = runner.official()
            ref = runner.train_fn(net, True) if args.kind == "train" else runner.infer_fn(net, True)
        switch = _switches()[args.switch]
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
