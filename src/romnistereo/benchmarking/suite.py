"""A ``romni-bench`` run: for every case (and, for network cases, every backend) the workers it needs, merged into
one JSON entry.

The report is keyed by case name; a network case run with a backend other than ``auto`` is keyed
``CASE@BACKEND`` (so ``infer_C4`` is always the accelerated network, and ``--backend auto,reference`` puts
``infer_C4@reference`` beside it). Each network entry names its ``backend`` and the ``accelerations`` applied.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from collections.abc import Mapping
from typing import Any

from romnistereo.benchmarking.cases import AUX_CASES, SIZES, parse_case, write_weights
from romnistereo.benchmarking.report import machine_info, native_bf16, write_json
from romnistereo.benchmarking.worker import spawn, worker_env

DEFAULT_BACKEND = "auto"


def entry_key(case: str, backend: str) -> str:
    """The report's key of a case's entry for one backend."""
    return case if case in AUX_CASES or backend == DEFAULT_BACKEND else f"{case}@{backend}"


def run_case(case: str, backend: str, args: argparse.Namespace, env: Mapping[str, str], workdir: str,
             ref_memory: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    """One entry: the case's workers and what they reported. ``ref_memory`` keeps the official network's memory
    results by case, so that a case run with several backends measures it once."""
    base = {"case": case, "size": args.size, "cache_dir": args.cache_dir, "threads": args.threads,
            "repeats": args.repeats, "warmup": args.warmup, "iters": args.iters, "device": args.device,
            "reference_repo": args.reference_repo, "rig_config": args.rig_config}
    entry: dict[str, Any] = {"case": case, "size": args.size}
    start = time.perf_counter()
    if case in AUX_CASES:
        spec = dict(base, job=case, frames=args.frames if case != "synth_render" else args.synth_frames,
                    synth_workers=args.synth_workers)
        if case == "dataloader":
            spec["repeats"] = max(1, min(args.repeats, 3))
        entry.update(spawn(spec, env, args.timeout))
    else:
        kind, c, precision, memory = parse_case(case)
        base["backend"] = entry["backend"] = backend
        weights = os.path.join(workdir, f"weights_C{c}.pth")
        if not os.path.exists(weights):
            write_weights(weights, c, SIZES[args.size].num_invdepth, (args.weights or {}).get(c), args.seed)
        spec = dict(base, job="timing", weights_path=weights, stages=args.stages, floors=args.floors)
        if precision == "bf16" and args.device == "cpu" and not native_bf16():
            # oneDNN emulates bf16 without AVX512-BF16/AMX (~3 GFLOP/s): one timed run is all that fits.
            spec.update(repeats=1, warmup=1, stages=False)
            entry["note"] = "bf16 emulated on this CPU (no AVX512-BF16/AMX): 1 timed run; slower than fp32 here"
        entry.update(spawn(spec, env, args.timeout))
        if not args.no_memory and "error" not in entry:
            for impl in ("ours", "ref") if args.reference_repo else ("ours",):
                if impl == "ref" and ref_memory is not None and case in ref_memory:
                    mem = ref_memory[case]
                else:
                    mem = spawn(dict(base, job="memory", impl=impl, weights_path=weights), env, args.timeout)
                if "error" in mem:
                    entry[f"{impl}_memory_error"] = mem
                    continue
                if impl == "ref" and ref_memory is not None:
                    ref_memory[case] = mem
                entry[f"{impl}_peak_mb"] = mem["peak_mb"]
                entry[f"{impl}_rss_before_mb"] = mem["rss_before_mb"]
            if "ours_peak_mb" in entry and "ref_peak_mb" in entry:
                entry["mem_ratio"] = entry["ours_peak_mb"] / entry["ref_peak_mb"]
        entry["precision"] = precision
        if kind == "train":
            entry["memory_mode"] = memory
        entry["weights"] = (args.weights or {}).get(c) or f"random init (seed {args.seed})"
    if "ours_s" in entry and "ref_s" in entry:
        entry["ratio"] = entry["ref_s"] / entry["ours_s"]
    entry["case_wall_s"] = time.perf_counter() - start
    try:
        entry["loadavg_after"] = os.getloadavg()
    except OSError:
        pass
    return entry


def run_suite(args: argparse.Namespace, cases: list[str], backends: list[str], command: str) -> dict[str, Any]:
    """Every case's entries, keyed by :func:`entry_key`; written to ``args.json`` after each one."""
    env = worker_env(os.environ, args.omp_passive)
    tmp = tempfile.mkdtemp(prefix="romni-bench-")
    if not args.cache_dir:
        args.cache_dir = os.path.join(tmp, "cache")
    machine = machine_info()
    machine["omp_wait_policy"] = env.get("OMP_WAIT_POLICY")  # the workers'
    report: dict[str, Any] = {}
    ref_memory: dict[str, dict[str, Any]] = {}
    try:
        for case in cases:
            for backend in (backends[:1] if case in AUX_CASES else backends):
                label = case if case in AUX_CASES else f"{case}, backend {backend}"
                print(f"[romni-bench] {label} ({args.size}) ...", flush=True)
                entry = run_case(case, backend, args, env, tmp, ref_memory)
                entry["machine"], entry["command"] = machine, command
                report[entry_key(case, backend)] = entry
                if args.json:
                    write_json(args.json, report)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return report
