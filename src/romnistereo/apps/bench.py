"""``romni-bench``: speed, peak memory and output parity of our RomniStereo, optionally beside the official code.

Every case runs in fresh subprocesses (so that one case's allocations cannot inflate another's peak):

* a *timing* worker builds both networks with the same weights (written once as an official checkpoint and
  loaded by each through its own loader), runs them on the same inputs in the same process, interleaved
  (ours, official, ours, official, ...) after a warm-up, and reports the median (and min) of the repeats, the
  output difference and, with ``--stages``, each stage's time from ``torch.profiler`` ranges (and, with
  ``--floors``, its FLOPs and bytes moved, and the conv rate and copy bandwidth that turn them into floors);
* one *memory* worker per implementation runs the case once from a fresh process and reports its RSS
  high-water mark (``VmHWM`` of /proc/self/status, whole process, so torch's own ~300 MB are in both; elsewhere
  ``ru_maxrss``) and the RSS just before the case (``rss_before_mb``); on CUDA ``torch.cuda.max_memory_allocated``.

Our network runs with the accelerations of ``--backend`` (``romnistereo.accel.accelerate``): ``auto`` (every one
that supports the device) or ``reference`` (none); ``--backend auto,reference`` runs each network case with both,
the second entry keyed ``CASE@reference``. The official network is imported at run time from ``--reference-repo``
(a checkout of HalleyJiang/RomniStereo; it needs ``pip install -e '.[bench]'``); nothing of it is copied. The
harness is :mod:`romnistereo.benchmarking`; see BENCHMARKS.md for the numbers.

Examples::

    romni-bench --size synthetic --json bench.json
    romni-bench --size paper --reference-repo ~/RomniStereo --cases infer_C4,infer_C32,train_step_C4 --json paper.json
    romni-bench --size paper --backend auto,reference --cases train_step_C4 --stages --json backends.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from romnistereo.benchmarking.cases import CASE_FORMS, DEFAULT_CASES, SIZES, UnknownCaseError, check_case


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="romni-bench", description=(__doc__ or "").split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", choices=sorted(SIZES), default="synthetic",
                   help="paper: 4 x 768x800 -> 160x640, N=192; synthetic: 4 x 192x200 -> 64x256, N=64")
    p.add_argument("--reference-repo", help="a checkout of HalleyJiang/RomniStereo to compare with (imported at run "
                   "time; needs pip install -e '.[bench]')")
    p.add_argument("--cases", default=DEFAULT_CASES, help=f"comma-separated (default: {DEFAULT_CASES}); any of "
                   f"{CASE_FORMS}")
    p.add_argument("--backend", default="auto", help="our network's accelerations, comma-separated: auto (every "
                   "one that supports the device) and/or reference (none); each network case runs once per backend, "
                   "keyed CASE (auto) or CASE@BACKEND in the JSON (default: auto)")
    p.add_argument("--json", help="write the entries (one per case and backend) to this file")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per implementation after warm-up (median)")
    p.add_argument("--warmup", type=int, default=1, help="untimed runs first")
    p.add_argument("--iters", type=int, default=12, help="recurrent iterations")
    p.add_argument("--threads", type=int, help="torch threads in the workers (default: torch's default)")
    p.add_argument("--omp-passive", action="store_true", help="OMP_WAIT_POLICY=PASSIVE in the workers even where "
                   "the environment sets another policy (without one they get PASSIVE anyway; "
                   "OMP_WAIT_POLICY=ACTIVE measures spinning OpenMP threads)")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--weights", action="append", help="official-format checkpoint(s) (.pth) to load into both, "
                   "as PATH (its base_channel picks the cases) or C=PATH; default: a seeded random init")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stages", action="store_true", help="also time each stage (one extra, profiled run per "
                   "implementation)")
    p.add_argument("--floors", action="store_true", help="with --stages: count each stage's FLOPs and bytes and "
                   "measure the conv rate and copy bandwidth (slow: counting dispatches every op through Python)")
    p.add_argument("--no-memory", action="store_true", help="skip the peak-memory subprocesses")
    p.add_argument("--frames", type=int, default=16, help="frames for the dataloader case")
    p.add_argument("--synth-frames", type=int, default=4, help="frames rendered by the synth_render case")
    p.add_argument("--synth-workers", type=int, default=1, help="render processes for synth_render")
    p.add_argument("--rig-config", help="an OmniMVS config.yaml for the grids (default: ../shared Sunny, else the "
                   "embedded urban rig), scaled to the size's images")
    p.add_argument("--cache-dir", help="sweep-grid / synthetic-data cache (default: a temporary folder)")
    p.add_argument("--timeout", type=float, default=None, help="seconds per worker process")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.worker:
        from romnistereo.benchmarking.worker import run_worker

        run_worker(args.worker)
        return 0
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    if not cases:
        parser.error("--cases: no case given")
    for case in cases:
        try:
            check_case(case)
        except UnknownCaseError as err:
            parser.error(str(err))
    from romnistereo.accel import BACKENDS

    backends = list(dict.fromkeys(b.strip() for b in args.backend.split(",") if b.strip()))
    unknown = [b for b in backends if b not in BACKENDS]
    if unknown or not backends:
        parser.error(f"--backend {args.backend!r}: each backend must be one of {', '.join(BACKENDS)} "
                     "(comma-separated)")

    from romnistereo.benchmarking.cases import parse_weights
    from romnistereo.benchmarking.report import print_table, write_json
    from romnistereo.benchmarking.suite import run_suite

    args.weights = parse_weights(args.weights)
    if args.reference_repo:
        from romnistereo.benchmarking.official import import_official

        args.reference_repo = str(Path(args.reference_repo).expanduser().resolve())
        import_official(args.reference_repo)  # fail early, with the reason
    command = " ".join(["romni-bench", *(argv if argv is not None else sys.argv[1:])])
    report = run_suite(args, cases, backends, command)
    print_table(list(report.values()))
    if args.json:
        write_json(args.json, report)
        print(f"[romni-bench] wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
