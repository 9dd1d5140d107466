"""One measurement in a fresh process, so that one case's allocations cannot inflate another's peak.

The protocol: ``python -m romnistereo.benchmarking.worker SPEC_JSON`` runs the job ``SPEC_JSON["job"]`` (a key of
:data:`WORKERS`) and prints its result as one line, :data:`RESULT_TAG` followed by JSON; :func:`spawn` starts one
and reads that line back (or the error and the tail of stderr).

* ``timing`` builds both networks with the same weights (an official-format checkpoint loaded by each through its
  own loader), runs them on the same inputs interleaved (ours, official, ours, ...) after the warm-up, and reports
  every time, the median and min, the output difference and, with ``stages``, one profiled run's seconds per stage
  (and, with ``floors``, another run's FLOPs and bytes per stage and this machine's rates);
* ``memory`` runs one implementation once and reports the RSS high-water mark of the whole worker process
  (VmHWM, else ``ru_maxrss``; torch's own ~300 MB are in both) and the RSS just before the run; on CUDA
  ``torch.cuda.max_memory_allocated``;
* ``sweep_grid``, ``dataloader``, ``synth_render``: the grids' build, the training loader, the renderer.

Our network is accelerated right after it is built and moved to its device: ``romnistereo.accel.accelerate`` with
the spec's ``backend`` (``auto`` or ``reference``); the timing and memory results name the accelerations applied.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from romnistereo.benchmarking.cases import (
    MEMORY_MODES,
    SHARED_SUNNY,
    SIZES,
    load_size_rig,
    parse_case,
    size_grids,
    size_images,
)

RESULT_TAG = "ROMNI_BENCH_RESULT "
#: The folder holding the ``romnistereo`` package, put first on the workers' PYTHONPATH.
SRC = Path(__file__).resolve().parents[2]


def worker_env(environ: Mapping[str, str], omp_passive: bool = False) -> dict[str, str]:
    """The workers' environment: ``environ`` with ``OMP_WAIT_POLICY=PASSIVE`` (unless it sets a policy and
    ``omp_passive`` is False) and this package first on PYTHONPATH."""
    env = dict(environ)
    # NNPACK's thread pool and OpenMP's share the cores: OpenMP workers spinning after each parallel region take
    # them from NNPACK (BENCHMARKS.md). The variable only acts if set before torch loads OpenMP.
    if omp_passive or "OMP_WAIT_POLICY" not in env:
        env["OMP_WAIT_POLICY"] = "PASSIVE"
    env["PYTHONPATH"] = str(SRC) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def spawn(spec: dict[str, Any], env: Mapping[str, str], timeout: float | None) -> dict[str, Any]:
    """Run one job in a fresh process; its result, or ``{"error": ..., "stderr_tail": [...]}``."""
    cmd = [sys.executable, "-m", "romnistereo.benchmarking.worker", json.dumps(spec)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, env=dict(env), timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout} s"}
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith(RESULT_TAG):
            return json.loads(line[len(RESULT_TAG):])
    tail = (proc.stderr or proc.stdout).strip().splitlines()[-15:]
    return {"error": f"worker exited with {proc.returncode}", "stderr_tail": tail}


# ---------------------------------------------------------------------------------------------------------------
# Networks


def load_ours(path: str, precision: str, memory: str = "default") -> Any:
    """Our network from an official-format checkpoint, at a case's precision and training memory mode (plain: no
    acceleration applied)."""
    from romnistereo.model import build_model_from_checkpoint
    from romnistereo.accel.recompute import DEFAULT_LEVEL, recompute

    if memory not in MEMORY_MODES:
        raise ValueError(f"memory mode must be one of {tuple(MEMORY_MODES)}, got {memory!r}")
    level = MEMORY_MODES[memory]
    return recompute(build_model_from_checkpoint(path, precision=precision), level or DEFAULT_LEVEL)


def _rss_mb() -> float:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError):
        return float("nan")


def _peak_rss_mb() -> float:
    """This process image's RSS high-water mark. On Linux ``ru_maxrss`` carries the parent's peak across fork and
    exec (a worker reads at least its parent's peak), so VmHWM, which starts afresh at exec, comes first."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024


class Runner:
    """Builds one network case's inputs and networks and the functions that run them."""

    def __init__(self, spec: dict[str, Any]) -> None:
        import torch

        self.spec = spec
        self.size = SIZES[spec["size"]]
        self.kind, self.c, self.precision, self.memory = parse_case(spec["case"])
        self.backend = str(spec.get("backend", "auto"))
        self.device = torch.device(spec.get("device", "cpu"))
        self.grids = size_grids(self.size, spec["cache_dir"], spec.get("rig_config")).to(self.device)
        self.imgs = size_images(self.size).to(self.device)
        self.iters = int(spec.get("iters", 12))
        h, w = self.size.equirect_size
        g = torch.Generator().manual_seed(5)
        self.gt = (torch.rand(1, 1, h, w, generator=g) * (self.size.num_invdepth - 1)).to(self.device)
        self.valid = torch.ones_like(self.gt, dtype=torch.bool)
        self.accelerations: list[str] = []

    def ours(self, backend: str | None = None) -> Any:
        """Our network, accelerated with ``backend`` (default: the spec's); :attr:`accelerations` names what."""
        from romnistereo.accel import accelerate

        net = load_ours(self.spec["weights_path"], self.precision, self.memory).to(self.device)
        self.accelerations = list(accelerate(net, backend or self.backend, self.device))
        return net.train() if self.kind == "train" else net.eval()

    def official(self) -> Any:
        from romnistereo.benchmarking.official import import_official, load_official

        network = import_official(self.spec["reference_repo"])
        net = load_official(network, self.spec["weights_path"]).to(self.device)
        return net.train() if self.kind == "train" else net.eval()

    def infer_fn(self, net: Any, official: bool) -> Callable[[], Any]:
        import torch

        imgs, grids, iters = self.imgs, self.grids, self.iters
        if official:
            il, gl = [imgs[:, i] for i in range(4)], list(grids)

            def run() -> Any:
                with torch.no_grad():
                    return net(il, gl, iters, test_mode=True)
        else:

            def run() -> Any:
                with torch.no_grad():
                    return net(imgs, grids, iters, test_mode=True)
        return run

    def train_fn(self, net: Any, official: bool, phases: dict[str, list[float]] | None = None) -> Callable[[], Any]:
        import torch

        from romnistereo.model.loss import sequence_loss

        imgs, grids, iters = self.imgs, self.grids, self.iters
        opt = torch.optim.AdamW(net.parameters(), lr=5e-4, weight_decay=1e-5, eps=1e-8)
        il, gl = [imgs[:, i] for i in range(4)], list(grids)

        # CUDA runs asynchronously: without a sync at each boundary a phase's time is its launch time only.
        mark = self.sync if phases is not None else (lambda: None)

        def run() -> Any:
            t0 = time.perf_counter()
            preds = net(il, gl, iters) if official else net(imgs, grids, iters)
            loss = sequence_loss(preds, self.gt, self.valid)
            mark()
            t1 = time.perf_counter()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            mark()
            t2 = time.perf_counter()
            opt.step()
            mark()
            t3 = time.perf_counter()
            if phases is not None:
                for k, v in (("forward_s", t1 - t0), ("backward_s", t2 - t1), ("optimizer_s", t3 - t2)):
                    phases[k].append(v)
            return loss.detach()

        return run

    def fn(self, net: Any, official: bool, phases: dict[str, list[float]] | None = None) -> Callable[[], Any]:
        """One inference, or one training step (forward, loss, backward, AdamW step)."""
        return self.train_fn(net, official, phases) if self.kind == "train" else self.infer_fn(net, official)

    def sync(self) -> None:
        import torch

        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)


# ---------------------------------------------------------------------------------------------------------------
# Jobs


def worker_timing(spec: dict[str, Any]) -> dict[str, Any]:
    import torch

    from romnistereo.benchmarking.instrument import (
        count_stage_ops,
        measure_rates,
        official_stage_labels,
        profile_stages,
    )

    r = Runner(spec)
    with_ref = bool(spec.get("reference_repo"))
    nets: dict[str, Any] = {"ours": r.ours()}
    if with_ref:
        nets["ref"] = r.official()
    phases: dict[str, dict[str, list[float]]] = {k: defaultdict(list) for k in nets}
    fns = {k: r.fn(n, k == "ref", phases[k]) for k, n in nets.items()}
    out: dict[str, Any] = {"backend": r.backend, "accelerations": r.accelerations}
    first: dict[str, Any] = {}
    for k, fn in fns.items():  # warm-up; its outputs are the ones compared
        for _ in range(int(spec.get("warmup", 1))):
            first[k] = fn()
            r.sync()
        phases[k].clear()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(int(spec.get("repeats", 3))):
        for k, fn in fns.items():
            start = time.perf_counter()
            result = fn()
            r.sync()
            times[k].append(time.perf_counter() - start)
            first.setdefault(k, result)  # with --warmup 0 the first timed run's output is compared
    for k in fns:
        out[f"{k}_times"] = times[k]
        out[f"{k}_s"] = statistics.median(times[k])
        out[f"{k}_min_s"] = min(times[k])
        if phases[k]:
            out[f"{k}_phases"] = {p: statistics.median(v) for p, v in phases[k].items()}
    if with_ref:
        diff = (first["ours"].float() - first["ref"].float()).abs()
        out["max_abs_diff"] = float(diff.max())
        out["mean_abs_diff"] = float(diff.mean())
        if r.kind == "train":
            out["compared"] = "loss of the first training step"
        else:
            out["compared"] = "test-mode prediction (inverse-depth index, 0..N-1)"
    if spec.get("stages"):
        out["stages"] = {}
        for k, net in nets.items():
            fn = fns[k]

            def once(fn: Callable[[], Any] = fn) -> None:
                fn()
                r.sync()

            with official_stage_labels(net) if k == "ref" else contextlib.nullcontext():
                stages: dict[str, Any] = {"seconds": profile_stages(once)}
                if spec.get("floors"):
                    flops, nbytes = count_stage_ops(once)
                    stages["gflops"] = {n: v / 1e9 for n, v in flops.items()}
                    stages["gbytes"] = {n: v / 1e9 for n, v in nbytes.items()}
            out["stages"][k] = stages
        if spec.get("floors"):
            out["rates"] = measure_rates()
    out["torch_threads"] = torch.get_num_threads()
    return out


def worker_memory(spec: dict[str, Any]) -> dict[str, Any]:
    import torch

    r = Runner(spec)
    impl = spec["impl"]
    net = r.official() if impl == "ref" else r.ours()
    fn = r.fn(net, impl == "ref")
    if r.device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(r.device)
    before = _rss_mb()
    for _ in range(2 if r.kind == "train" else 1):  # training: the second step has the optimizer state too
        fn()
    r.sync()
    out: dict[str, Any] = {"peak_mb": _peak_rss_mb(), "rss_before_mb": before}
    if impl != "ref":
        out["accelerations"] = r.accelerations
    if r.device.type == "cuda":
        out["peak_mb"] = torch.cuda.max_memory_allocated(r.device) / 2**20
        out["rss_before_mb"] = float("nan")
    return out


def _sweep_table_class() -> Any:
    """Our precomputed sweep gather, wherever this version keeps it (None if it has none)."""
    for module in ("romnistereo.accel.sweep_table", "romnistereo.model.sweep"):
        try:
            return importlib.import_module(module).SweepTable
        except ModuleNotFoundError as err:
            if err.name != module:  # the module is there but broken: say so
                raise
        except AttributeError:
            continue
    return None


def worker_sweep_grid(spec: dict[str, Any]) -> dict[str, Any]:
    """Build time of the sweep grids (ours, the official builder), the cached load, and our SweepTable."""
    import numpy as np

    from romnistereo.geometry.sweep import SweepSpec, build_sweep_grids, load_or_build_sweep_grids

    size = SIZES[spec["size"]]
    rig = load_size_rig(size, spec.get("rig_config"))
    sweep = SweepSpec(size.equirect_size, size.num_invdepth)
    repeats = int(spec.get("repeats", 3))

    def timed(fn: Callable[[], Any]) -> tuple[list[float], Any]:
        times, result = [], None
        for _ in range(repeats):
            start = time.perf_counter()
            result = fn()
            times.append(time.perf_counter() - start)
        return times, result

    out: dict[str, Any] = {}
    t, grids = timed(lambda: build_sweep_grids(rig, sweep))
    out["ours_times"], out["ours_s"] = t, statistics.median(t)
    with tempfile.TemporaryDirectory() as cache:
        load_or_build_sweep_grids(rig, sweep, cache_dir=cache)
        t, _ = timed(lambda: load_or_build_sweep_grids(rig, sweep, cache_dir=cache))
        out["ours_cached_s"] = statistics.median(t)
    table = _sweep_table_class()
    if table is not None:
        hf, wf = (size.image_size[0] + 1) // 2, (size.image_size[1] + 1) // 2
        t, _ = timed(lambda: table(grids, (hf, wf)))
        out["ours_sweep_table_s"] = statistics.median(t)
    if spec.get("reference_repo"):
        from romnistereo.benchmarking.official import official_grid_builder

        build = official_grid_builder(spec["reference_repo"], rig, size.equirect_size, size.num_invdepth)
        t, theirs = timed(build)
        out["ref_times"], out["ref_s"] = t, statistics.median(t)
        theirs = np.stack([np.asarray(g) for g in theirs])
        diff = np.abs(theirs - grids.numpy())
        out["max_abs_diff"] = float(diff.max())
        out["mean_abs_diff"] = float(diff.mean())
        out["compared"] = "sweep grids (normalised fisheye coordinates)"
    return out


def worker_dataloader(spec: dict[str, Any]) -> dict[str, Any]:
    """Frames/s of the DataModule's training loader with its default workers (synthetic size: the synthetic
    DataModule; paper size: the Sunny frame through OmniMVSDataModule's dataset, repeated)."""
    import torch

    size = SIZES[spec["size"]]
    frames = int(spec.get("frames", 16))
    out: dict[str, Any] = {}
    if size.name == "synthetic":
        from romnistereo.data.datamodule import SyntheticDataModule
        from romnistereo.synth import PresetRenderer

        dm = SyntheticDataModule(train_sets=["omnithings"], test_sets=["omnithings"], frames=max(frames, 8),
                                 equirect_size=size.equirect_size, num_invdepth=size.num_invdepth,
                                 cache_dir=spec["cache_dir"], val_fraction=0.0, renderer=PresetRenderer())
        dm.setup("fit")
        loader = dm.train_dataloader()
        out["num_workers"] = dm.num_workers
    else:
        from torch.utils.data import DataLoader

        from romnistereo.data.datamodule import OmniMVSDataModule, collate
        from romnistereo.data.omnimvs import OmniMVSDataset, OmniMVSOptions

        if not (SHARED_SUNNY / "config.yaml").is_file():
            return {"skipped": "no ../shared/omnimvs_samples/sunny_single for paper-size frames"}
        dm = OmniMVSDataModule(root=SHARED_SUNNY.parent)
        opts = OmniMVSOptions(size.equirect_size, size.num_invdepth, augment=True)
        ds = torch.utils.data.ConcatDataset([OmniMVSDataset(SHARED_SUNNY, [1], opts)] * frames)
        loader = DataLoader(ds, batch_size=1, shuffle=True, num_workers=dm.num_workers,
                            persistent_workers=dm.num_workers > 0, collate_fn=collate)
        out["num_workers"] = dm.num_workers
        out["note"] = "the one Sunny frame (no GT: NaN targets), augmented, repeated; DataModule's default workers"
    epochs = int(spec.get("repeats", 2))
    rates = []
    it = iter(loader)
    next(it)  # start the workers
    for _ in range(epochs):
        count, start = 0, time.perf_counter()
        for _batch in loader:
            count += 1
        rates.append(count / (time.perf_counter() - start))
    out["frames_per_s"] = statistics.median(rates)
    out["ours_s"] = 1.0 / out["frames_per_s"]  # seconds per frame
    return out


def worker_synth_render(spec: dict[str, Any]) -> dict[str, Any]:
    """Frames/s of ``romnistereo.synth.generate_dataset`` (omnithings preset) at the size's scale."""
    try:
        from romnistereo.synth import generate_dataset
    except ImportError as err:
        return {"skipped": f"romnistereo.synth is not available ({err})"}
    size = SIZES[spec["size"]]
    frames = int(spec.get("frames", 4))
    workers = int(spec.get("synth_workers", 1))
    with tempfile.TemporaryDirectory() as root:
        res = generate_dataset("omnithings", Path(root) / "data", frames=frames, seed=0, scale=size.rig_scale,
                               workers=workers)
    return {"ours_s": res.seconds / res.frames, "frames_per_s": res.frames_per_second, "frames": frames,
            "workers": workers}


WORKERS: dict[str, Callable[[dict[str, Any]], dict[str, Any]]] = {
    "timing": worker_timing, "memory": worker_memory, "sweep_grid": worker_sweep_grid,
    "dataloader": worker_dataloader, "synth_render": worker_synth_render,
}


def run_worker(spec_json: str) -> None:
    """Run the job of a JSON spec in this process and print its result line."""
    spec = json.loads(spec_json)
    if spec.get("threads"):
        import torch

        torch.set_num_threads(int(spec["threads"]))
    result = WORKERS[spec["job"]](spec)
    print(RESULT_TAG + json.dumps(result), flush=True)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit("usage: python -m romnistereo.benchmarking.worker SPEC_JSON")
    run_worker(sys.argv[1])
