"""``romni-bench``: speed, peak memory and output parity of our RomniStereo, optionally beside the official code.

Every case runs in fresh subprocesses (so that one case's allocations cannot inflate another's peak):

* a *timing* worker builds both networks with the same weights (written once as an official checkpoint and
  loaded by each through its own loader), runs them on the same inputs in the same process, interleaved
  (ours, official, ours, official, ...) after a warm-up, and reports the median (and min) of the repeats, the
  output difference and, with ``--stages``, each stage's time (and its FLOPs, bytes moved and the floor they
  imply at the measured conv rate / copy bandwidth);
* one *memory* worker per implementation runs the case once from a fresh process and reports its RSS
  high-water mark (``resource.getrusage(RUSAGE_SELF).ru_maxrss``, whole process, so torch's own ~300 MB are in
  both) and the RSS just before the case (``rss_before_mb``); on CUDA ``torch.cuda.max_memory_allocated``.

The official network is imported at run time from ``--reference-repo`` (a checkout of HalleyJiang/RomniStereo;
it needs ``pip install -e '.[bench]'``); nothing of it is copied. See BENCHMARKS.md for the numbers.

Examples::

    romni-bench --size synthetic --json bench.json
    romni-bench --size paper --reference-repo ~/RomniStereo --cases infer_C4,infer_C32,train_step_C4 --json paper.json
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib
import json
import math
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

RESULT_TAG = "ROMNI_BENCH_RESULT "
DEFAULT_CASES = (
    "infer_C4,infer_C8,infer_C32,infer_C64,infer_C4_bf16,infer_C32_bf16,train_step_C4,train_step_C4_keepall,"
    "train_step_C4_lowmem,"
    "sweep_grid,dataloader,synth_render"
)
SHARED_SUNNY = Path(__file__).resolve().parents[4] / "shared" / "omnimvs_samples" / "sunny_single"


# ---------------------------------------------------------------------------------------------------------------
# Sizes


@dataclass(frozen=True)
class Size:
    """One benchmark size: fisheye images -> panorama, N inverse depths, and the rig used for the grids."""

    name: str
    image_size: tuple[int, int]
    equirect_size: tuple[int, int]
    num_invdepth: int
    rig_scale: float  # of the urban rig (768x800)


SIZES = {
    "paper": Size("paper", (768, 800), (160, 640), 192, 1.0),
    "synthetic": Size("synthetic", (192, 200), (64, 256), 64, 0.25),
}


def load_size_rig(size: Size, rig_config: str | None = None) -> Any:
    """The rig of a size: ``rig_config`` if given, else the Sunny calibration (../shared) or the embedded urban rig,
    scaled to the size's images."""
    from romnistereo.geometry.rig import load_rig

    if rig_config:
        rig = load_rig(rig_config)
    elif (SHARED_SUNNY / "config.yaml").is_file():
        rig = load_rig(SHARED_SUNNY / "config.yaml")
    else:
        from romnistereo.synth import load_calibration

        rig = load_calibration("urban")
    if tuple(rig.image_size) != tuple(size.image_size):
        rig = rig.scaled(size.image_size[0] / rig.image_size[0])
    return rig


def size_grids(size: Size, cache_dir: str, rig_config: str | None = None) -> Any:
    from romnistereo.geometry.sweep import SweepSpec, load_or_build_sweep_grids

    spec = SweepSpec(size.equirect_size, size.num_invdepth)
    return load_or_build_sweep_grids(load_size_rig(size, rig_config), spec, cache_dir=cache_dir)


def size_images(size: Size, seed: int = 0) -> Any:
    """[1, 4, 1, H, W] inputs: the real Sunny frame (normalised as the data pipeline does) at the paper size when
    ../shared is there, else a fixed random image."""
    import numpy as np
    import torch

    if size.name == "paper" and (SHARED_SUNNY / "config.yaml").is_file():
        try:
            from romnistereo.data.omnimvs import OmniMVSDataset, OmniMVSOptions

            ds = OmniMVSDataset(SHARED_SUNNY, [1], OmniMVSOptions(size.equirect_size, size.num_invdepth))
            return ds[0]["images"][None].float()
        except Exception:  # noqa: BLE001 - fall back to random inputs
            pass
    g = np.random.default_rng(seed)
    return torch.from_numpy(g.standard_normal((1, 4, 1, *size.image_size)).astype(np.float32))


# ---------------------------------------------------------------------------------------------------------------
# Networks


def import_official(repo: str) -> Any:
    """``module.network`` of an official checkout (sys.path insert at run time; the names ``module`` and ``utils``
    are the official top-level packages)."""
    repo = str(Path(repo).expanduser().resolve())
    if not (Path(repo) / "module" / "network.py").is_file():
        raise SystemExit(f"--reference-repo {repo}: no module/network.py (a checkout of HalleyJiang/RomniStereo?)")
    for name in list(sys.modules):
        if name.split(".")[0] in ("module", "utils"):
            del sys.modules[name]
    sys.path.insert(0, repo)
    import warnings

    warnings.filterwarnings("ignore", category=FutureWarning)
    try:
        return importlib.import_module("module.network")
    except ImportError as err:
        raise SystemExit(f"the official network does not import ({err}); pip install -e '.[bench]'") from err


def write_weights(path: str, base_channel: int, num_invdepth: int, weights: str | None, seed: int) -> None:
    """An official-format checkpoint to load into both networks: ``weights`` (official .pth, or ours) re-saved, or
    a seeded random initialisation with non-trivial BatchNorm statistics."""
    import torch

    from romnistereo.model import RomniStereo, build_model_from_checkpoint, save_official_checkpoint

    if weights:
        model = build_model_from_checkpoint(weights, num_invdepth=num_invdepth)
        if model.base_channel != base_channel:
            raise SystemExit(f"--weights {weights} has base_channel {model.base_channel}, "
                             f"the case needs {base_channel}")
    else:
        torch.manual_seed(seed)
        model = RomniStereo(base_channel=base_channel, num_invdepth=num_invdepth)
        g = torch.Generator().manual_seed(seed + 1)
        with torch.no_grad():
            for m in model.modules():
                if isinstance(m, torch.nn.BatchNorm2d):
                    m.running_mean.copy_(torch.rand(m.running_mean.shape, generator=g) - 0.5)
                    m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) + 0.5)
            # Untrained residual steps would leave the estimate clamped at 0 (a constant output that hides any
            # difference): a bias that walks it to mid-range in 12 iterations makes the output depend on the data.
            model.update_block.depth_head.conv2.bias.fill_(num_invdepth / 2 / 2 / 12)
    save_official_checkpoint(model, path)


#: Training memory modes of a case name's suffix and the ``recompute`` level each one sets: none (the model's
#: default level), ``_light``, ``_cheap``, ``_keepall`` (keep every activation) and ``_lowmem`` (recompute all).
MEMORY_MODES = {"default": None, "light": "light", "cheap": "cheap", "keepall": "none", "lowmem": "all"}


def load_ours(path: str, precision: str, memory: str = "default") -> Any:
    from romnistereo.model import build_model_from_checkpoint

    if memory not in MEMORY_MODES:
        raise ValueError(f"memory mode must be one of {tuple(MEMORY_MODES)}, got {memory!r}")
    level = MEMORY_MODES[memory]
    return build_model_from_checkpoint(path, precision=precision, **({} if level is None else {"recompute": level}))


def load_official(network: Any, path: str) -> Any:
    import torch

    snapshot = torch.load(path, map_location="cpu", weights_only=False)
    opts = dict(snapshot["net_opts"])
    try:
        from easydict import EasyDict

        opts = EasyDict(opts)
    except ImportError:
        pass
    net = network.ROmniStereo(opts)
    state = {k[len("module."):] if k.startswith("module.") else k: v for k, v in snapshot["net_state_dict"].items()}
    net.load_state_dict(state, strict=True)
    return net


# ---------------------------------------------------------------------------------------------------------------
# Stage timers (wrapping at run time; nothing of the official code is changed or copied)


class StageTimer:
    """Accumulates wall time (and optionally FLOPs / bytes from :class:`OpCounter`) per named stage."""

    def __init__(self, counter: OpCounter | None = None) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.flops: dict[str, float] = defaultdict(float)
        self.bytes: dict[str, float] = defaultdict(float)
        self.counter = counter
        self._undo: list[tuple[Any, str, Any, bool]] = []
        self._depth: dict[str, int] = defaultdict(int)

    def _wrap(self, fn: Callable, label: str) -> Callable:
        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            self._depth[label] += 1
            outer = self._depth[label] == 1
            f0, b0 = (self.counter.flops, self.counter.bytes) if self.counter and outer else (0.0, 0.0)
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                if outer:
                    self.seconds[label] += time.perf_counter() - start
                    if self.counter:
                        self.flops[label] += self.counter.flops - f0
                        self.bytes[label] += self.counter.bytes - b0
                self._depth[label] -= 1

        return wrapper

    def attr(self, obj: Any, name: str, label: str) -> None:
        had = name in vars(obj)
        raw = vars(obj)[name] if had else None  # as stored (a staticmethod stays one)
        wrapped = self._wrap(getattr(obj, name), label)
        setattr(obj, name, staticmethod(wrapped) if isinstance(raw, staticmethod) else wrapped)
        self._undo.append((obj, name, raw, had))

    def restore(self) -> None:
        for obj, name, raw, had in reversed(self._undo):
            if had:
                setattr(obj, name, raw)
            else:
                delattr(obj, name)
        self._undo.clear()


def instrument_ours(t: StageTimer, model: Any) -> None:
    """Our stages; and, prefixed ``kernel.`` / ``backward.`` (they overlap the stages and each other), the Winograd
    kernels of both passes and the fused volume pass's backward: a training step's time by wall clock, which
    ``torch.profiler`` overstates for code of many small ops."""
    import romnistereo.model.romnistereo as romni
    from romnistereo.accel import fastconv
    from romnistereo.model import generators
    from romnistereo.model.corr import CorrPyramid

    t.attr(model.encoder, "forward", "encoder")
    t.attr(model, "_volumes_fast", "sweep+volume_gen+corr")
    t.attr(model, "sweep_table", "sweep_table")
    t.attr(CorrPyramid, "_build", "corr_pyramid")
    t.attr(CorrPyramid, "__call__", "corr_lookup")
    t.attr(model.context, "initial", "context")
    t.attr(model.context, "lookup", "context")
    t.attr(model.update_block, "forward", "update")
    t.attr(model.update_block.encoder, "features", "update.motion_encoder")
    t.attr(model.update_block.gru, "forward", "update.gru")
    t.attr(model.update_block.depth_head, "forward", "update.heads")
    t.attr(model.update_block.mask, "forward", "update.heads")
    t.attr(romni, "convex_upsample", "upsample")
    t.attr(fastconv, "_nnpack", "kernel.nnpack")  # forward convs and input gradients
    t.attr(fastconv, "winograd_weight_grad", "kernel.winograd_weight_grad")
    t.attr(fastconv._PointwiseConv, "backward", "kernel.pointwise_backward")
    t.attr(generators._OppositeVolumes, "backward", "backward.volumes")


def instrument_official(t: StageTimer, net: Any) -> None:
    corr = sys.modules["module.corr"].CorrBlock1D
    t.attr(net.encoder, "forward", "encoder")
    t.attr(net, "spherical_sweep", "sweep")
    t.attr(net.volume_gen, "forward", "volume_gen")
    t.attr(corr, "__init__", "corr_pyramid")
    t.attr(corr, "__call__", "corr_lookup")
    t.attr(net, "volume_sample", "context")
    t.attr(net.state_conv, "forward", "context")
    t.attr(net.update_block, "forward", "update")
    t.attr(net.update_block.encoder, "forward", "update.motion_encoder")
    t.attr(net.update_block.gru, "forward", "update.gru")
    t.attr(net.update_block.depth_head, "forward", "update.heads")
    t.attr(net.update_block.mask, "forward", "update.heads")
    t.attr(net, "upsample_invdepth_idx", "upsample")


class OpCounter:
    """FLOPs (torch's FlopCounterMode formulas: convs, matmuls) and bytes moved (every aten op's distinct input
    and output tensors, once each: what eager execution reads and writes) while active."""

    def __init__(self) -> None:
        self.flops = 0.0
        self.bytes = 0.0

    @contextlib.contextmanager
    def active(self) -> Iterator[None]:
        import torch
        from torch.utils._python_dispatch import TorchDispatchMode
        from torch.utils.flop_counter import FlopCounterMode

        counter = self

        class _Bytes(TorchDispatchMode):
            def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # noqa: ANN001, ANN204
                out = func(*args, **(kwargs or {}))
                seen: set[int] = set()
                total = 0
                for t in torch.utils._pytree.tree_leaves((args, kwargs, out)):
                    if isinstance(t, torch.Tensor) and not t.is_sparse and t.layout == torch.strided:
                        key = id(t)
                        if key not in seen:
                            seen.add(key)
                            total += t.numel() * t.element_size()
                counter.bytes += total
                return out

        flop_mode = FlopCounterMode(display=False)
        with flop_mode, _Bytes():
            last = [0]

            def sync() -> None:
                now = flop_mode.get_total_flops()
                counter.flops += now - last[0]
                last[0] = now

            self._sync = sync
            try:
                yield
            finally:
                sync()

    def refresh(self) -> None:
        sync = getattr(self, "_sync", None)
        if sync is not None:
            sync()


def measure_rates(threads: int | None) -> dict[str, float]:
    """This machine's fp32 3x3 conv rate (128 -> 127 channels at 80 x 320, oneDNN and NNPACK Winograd) and copy
    bandwidth (a 256 MB clone), for the stage floors."""
    import torch
    import torch.nn.functional as F

    x = torch.randn(1, 128, 80, 320)
    w = torch.randn(127, 128, 3, 3)
    flops = 2 * 128 * 127 * 9 * 80 * 320

    def best(fn: Callable[[], Any], n: int = 5) -> float:
        fn()
        times = []
        for _ in range(n):
            start = time.perf_counter()
            fn()
            times.append(time.perf_counter() - start)
        return min(times)

    rates: dict[str, float] = {}
    with torch.no_grad():
        rates["conv_gflops"] = flops / best(lambda: F.conv2d(x, w, padding=1)) / 1e9
        try:
            torch._nnpack_available()
            rates["winograd_gflops"] = flops / best(lambda: torch._nnpack_spatial_convolution(x, w, None, [1, 1],
                                                                                               [1, 1])) / 1e9
        except Exception:  # noqa: BLE001
            pass
        big = torch.empty(64 << 20)
        big.fill_(1.0)
        rates["copy_gbps"] = 2 * big.numel() * 4 / best(lambda: big.clone(), 3) / 1e9
        # bf16 (channels-last, what autocast would run)
        xb = x.to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
        wb = w.to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
        rates["bf16_conv_gflops"] = flops / best(lambda: F.conv2d(xb, wb, padding=1), 2) / 1e9
    return rates


# ---------------------------------------------------------------------------------------------------------------
# Worker: one measurement in this process


def _rss_mb() -> float:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError):
        return float("nan")


def _maxrss_mb() -> float:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024


def _case_parts(case: str) -> tuple[str, int, str, str]:
    """'infer_C32_bf16' -> ('infer', 32, 'bf16', 'default'); 'train_step_C4_lowmem' -> ('train', 4, 'fp32',
    'lowmem'); 'train_step_C4_keepall' -> (..., 'keepall'): kind, C, precision, memory mode (:data:`MEMORY_MODES`)."""
    parts = case.split("_")
    kind = "train" if case.startswith("train_step") else "infer"
    c = next(int(p[1:]) for p in parts if p.startswith("C") and p[1:].isdigit())
    precision = "bf16" if "bf16" in parts else "fp32"
    memory = next((m for m in MEMORY_MODES if m != "default" and m in parts), "default")
    return kind, c, precision, memory


class _Runner:
    """Builds one case's inputs and networks and runs them."""

    def __init__(self, spec: dict[str, Any]) -> None:
        import torch

        self.spec = spec
        self.size = SIZES[spec["size"]]
        self.kind, self.c, self.precision, self.memory = _case_parts(spec["case"])
        self.device = torch.device(spec.get("device", "cpu"))
        self.grids = size_grids(self.size, spec["cache_dir"], spec.get("rig_config")).to(self.device)
        self.imgs = size_images(self.size).to(self.device)
        self.iters = int(spec.get("iters", 12))
        h, w = self.size.equirect_size
        g = torch.Generator().manual_seed(5)
        self.gt = (torch.rand(1, 1, h, w, generator=g) * (self.size.num_invdepth - 1)).to(self.device)
        self.valid = torch.ones_like(self.gt, dtype=torch.bool)

    def ours(self) -> Any:
        net = load_ours(self.spec["weights_path"], self.precision, self.memory).to(self.device)
        return net.train() if self.kind == "train" else net.eval()

    def official(self) -> Any:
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

        def run() -> Any:
            t0 = time.perf_counter()
            preds = net(il, gl, iters) if official else net(imgs, grids, iters)
            loss = sequence_loss(preds, self.gt, self.valid)
            t1 = time.perf_counter()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            t2 = time.perf_counter()
            opt.step()
            t3 = time.perf_counter()
            if phases is not None:
                for k, v in (("forward_s", t1 - t0), ("backward_s", t2 - t1), ("optimizer_s", t3 - t2)):
                    phases[k].append(v)
            return loss.detach()

        return run

    def sync(self) -> None:
        import torch

        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)


def worker_timing(spec: dict[str, Any]) -> dict[str, Any]:
    import torch

    r = _Runner(spec)
    with_ref = bool(spec.get("reference_repo"))
    nets: dict[str, Any] = {"ours": r.ours()}
    if with_ref:
        nets["ref"] = r.official()
    phases: dict[str, dict[str, list[float]]] = {k: defaultdict(list) for k in nets}
    fns = {k: (r.train_fn(n, k == "ref", phases[k]) if r.kind == "train" else r.infer_fn(n, k == "ref"))
           for k, n in nets.items()}
    out: dict[str, Any] = {}
    first: dict[str, Any] = {}
    for k, fn in fns.items():  # warm-up (also builds our sweep tables); its outputs are compared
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
        a, b = first["ours"].float(), first["ref"].float()
        diff = (a - b).abs()
        out["max_abs_diff"] = float(diff.max())
        out["mean_abs_diff"] = float(diff.mean())
        if r.kind == "train":
            out["compared"] = "loss of the first training step"
        else:
            out["compared"] = "test-mode prediction (inverse-depth index, 0..N-1)"
    if spec.get("stages"):
        counter = OpCounter() if spec.get("floors") else None
        out["stages"] = {}
        for k, net in nets.items():
            timer = StageTimer(counter)
            (instrument_official if k == "ref" else instrument_ours)(timer, net)
            try:
                with counter.active() if counter else contextlib.nullcontext():
                    if counter:
                        # Count every stage's ops: the FLOP counter only sees ops between syncs.
                        _sync_counter_on_stage_exit(timer, counter)
                    fns[k]()
                    r.sync()
            finally:
                timer.restore()
            out["stages"][k] = {"seconds": dict(timer.seconds)}
            if counter:
                out["stages"][k]["gflops"] = {n: v / 1e9 for n, v in timer.flops.items()}
                out["stages"][k]["gbytes"] = {n: v / 1e9 for n, v in timer.bytes.items()}
        if spec.get("floors"):
            out["rates"] = measure_rates(spec.get("threads"))
    out["torch_threads"] = torch.get_num_threads()
    return out


def _sync_counter_on_stage_exit(timer: StageTimer, counter: OpCounter) -> None:
    """Make the StageTimer refresh the FLOP counter before reading it (FlopCounterMode totals are lazy)."""
    original = timer._wrap

    def wrap(fn: Callable, label: str) -> Callable:
        inner = original(fn, label)

        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            counter.refresh()
            try:
                return inner(*args, **kwargs)
            finally:
                counter.refresh()

        return wrapper

    timer._wrap = wrap  # type: ignore[method-assign]


def worker_memory(spec: dict[str, Any]) -> dict[str, Any]:
    import torch

    r = _Runner(spec)
    impl = spec["impl"]
    net = r.official() if impl == "ref" else r.ours()
    fn = r.train_fn(net, impl == "ref") if r.kind == "train" else r.infer_fn(net, impl == "ref")
    if r.device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(r.device)
    before = _rss_mb()
    for _ in range(2 if r.kind == "train" else 1):  # training: the second step has the optimizer state too
        fn()
    r.sync()
    out = {"peak_mb": _maxrss_mb(), "rss_before_mb": before}
    if r.device.type == "cuda":
        out["peak_mb"] = torch.cuda.max_memory_allocated(r.device) / 2**20
        out["rss_before_mb"] = float("nan")
    return out


def worker_sweep_grid(spec: dict[str, Any]) -> dict[str, Any]:
    """Build time of the sweep grids (ours, the official builder), the cached load, and our SweepTable."""
    import numpy as np

    from romnistereo.geometry.sweep import SweepSpec, build_sweep_grids, load_or_build_sweep_grids
    from romnistereo.model.sweep import SweepTable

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
    hf, wf = (size.image_size[0] + 1) // 2, (size.image_size[1] + 1) // 2
    t, _ = timed(lambda: SweepTable(grids, (hf, wf)))
    out["ours_sweep_table_s"] = statistics.median(t)
    if spec.get("reference_repo"):
        import types

        import_official(spec["reference_repo"])
        _stub_missing(("torchvision", "torchvision.transforms", "open3d"))
        dataset = importlib.import_module("dataset")
        ocam_mod = importlib.import_module("utils.ocam")
        common = importlib.import_module("utils.common")
        ocams = []
        for cam_cfg in rig.to_config()["cameras"]:
            ocam = ocam_mod.OcamModel()
            ocam.setConfig(cam_cfg)
            ocams.append(ocam)
        # The official Dataset's own sweep set-up and grid builder, on an object with just the attributes they
        # read (the Dataset constructor itself wants a whole dataset folder).
        holder = types.SimpleNamespace(equirect_size=list(size.equirect_size), phi_deg=45.0, phi2_deg=-1.0,
                                       min_depth=rig.min_depth, max_depth=1.0 / common.EPS,
                                       num_invdepth=size.num_invdepth, num_downsample=1, ocams=ocams)
        dataset.Dataset._Dataset__initSweep(holder, load_lut=False)
        t, theirs = timed(lambda: dataset.Dataset.buildLookupTable(holder))
        out["ref_times"], out["ref_s"] = t, statistics.median(t)
        theirs = np.stack([np.asarray(g) for g in theirs])
        diff = np.abs(theirs - grids.numpy())
        out["max_abs_diff"] = float(diff.max())
        out["mean_abs_diff"] = float(diff.mean())
        out["compared"] = "sweep grids (normalised fisheye coordinates)"
    return out


def _stub_missing(names: tuple[str, ...]) -> None:
    """The official dataset.py imports torchvision's augmentations and open3d at its top; its grid builder uses
    neither. Stand in empty modules for those that are not installed (this worker process only)."""
    import types

    for name in names:
        try:
            importlib.import_module(name)
        except ImportError:
            stub = types.ModuleType(name)
            stub.__getattr__ = lambda attr, _n=name: None  # type: ignore[attr-defined]
            sys.modules[name] = stub
            parent, _, child = name.rpartition(".")
            if parent in sys.modules:
                setattr(sys.modules[parent], child, stub)


def worker_dataloader(spec: dict[str, Any]) -> dict[str, Any]:
    """Frames/s of the DataModule's training loader with its default workers (synthetic size: the synthetic
    DataModule; paper size: the Sunny frame through OmniMVSDataModule's dataset, repeated)."""
    import torch

    size = SIZES[spec["size"]]
    frames = int(spec.get("frames", 16))
    out: dict[str, Any] = {}
    if size.name == "synthetic":
        from romnistereo.data.datamodule import SyntheticDataModule

        dm = SyntheticDataModule(train_sets=["omnithings"], test_sets=["omnithings"], frames=max(frames, 8),
                                 equirect_size=size.equirect_size, num_invdepth=size.num_invdepth,
                                 cache_dir=spec["cache_dir"], val_fraction=0.0)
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


WORKERS = {"timing": worker_timing, "memory": worker_memory, "sweep_grid": worker_sweep_grid,
           "dataloader": worker_dataloader, "synth_render": worker_synth_render}


def run_worker(spec_json: str) -> None:
    spec = json.loads(spec_json)
    if spec.get("threads"):
        import torch

        torch.set_num_threads(int(spec["threads"]))
    result = WORKERS[spec["job"]](spec)
    print(RESULT_TAG + json.dumps(result), flush=True)


# ---------------------------------------------------------------------------------------------------------------
# Orchestration


def _spawn(spec: dict[str, Any], env: dict[str, str], timeout: float | None) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "romnistereo.apps.bench", "--worker", json.dumps(spec)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout} s"}
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith(RESULT_TAG):
            return json.loads(line[len(RESULT_TAG):])
    tail = (proc.stderr or proc.stdout).strip().splitlines()[-15:]
    return {"error": f"worker exited with {proc.returncode}", "stderr_tail": tail}


def machine_info() -> dict[str, Any]:
    import torch

    from romnistereo.training.module import cpu_model_name

    info = {"cpu": cpu_model_name(), "cores": os.cpu_count(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(), "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available()
            else None, "mkldnn_bf16": _native_bf16(), "capability": _cpu_capability()}
    try:
        info["loadavg"] = os.getloadavg()
    except OSError:
        pass
    return info


def _native_bf16() -> bool:
    import torch

    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except Exception:  # noqa: BLE001
        return False


def _cpu_capability() -> str:
    import torch

    try:
        return str(torch.backends.cpu.get_cpu_capability())
    except Exception:  # noqa: BLE001
        return "unknown"


def run_case(case: str, args: argparse.Namespace, env: dict[str, str], workdir: str) -> dict[str, Any]:
    base = {"case": case, "size": args.size, "cache_dir": args.cache_dir, "threads": args.threads,
            "repeats": args.repeats, "warmup": args.warmup, "iters": args.iters, "device": args.device,
            "reference_repo": args.reference_repo, "rig_config": args.rig_config}
    entry: dict[str, Any] = {"case": case, "size": args.size}
    start = time.perf_counter()
    if case in ("sweep_grid", "dataloader", "synth_render"):
        spec = dict(base, job=case, frames=args.frames if case != "synth_render" else args.synth_frames,
                    synth_workers=args.synth_workers)
        if case == "dataloader":
            spec["repeats"] = max(1, min(args.repeats, 3))
        entry.update(_spawn(spec, env, args.timeout))
    else:
        kind, c, precision, memory = _case_parts(case)
        weights = os.path.join(workdir, f"weights_C{c}.pth")
        if not os.path.exists(weights):
            write_weights(weights, c, SIZES[args.size].num_invdepth, (args.weights or {}).get(c), args.seed)
        spec = dict(base, job="timing", weights_path=weights, stages=args.stages, floors=args.floors)
        if precision == "bf16" and args.device == "cpu" and not _native_bf16():
            # oneDNN emulates bf16 without AVX512-BF16/AMX (~3 GFLOP/s): one timed run is all that fits.
            spec.update(repeats=1, warmup=1, stages=False)
            entry["note"] = "bf16 emulated on this CPU (no AVX512-BF16/AMX): 1 timed run; slower than fp32 here"
        entry.update(_spawn(spec, env, args.timeout))
        if not args.no_memory and "error" not in entry:
            for impl in ("ours", "ref") if args.reference_repo else ("ours",):
                mem = _spawn(dict(base, job="memory", impl=impl, weights_path=weights), env, args.timeout)
                if "error" in mem:
                    entry[f"{impl}_memory_error"] = mem
                    continue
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


def _fmt(v: Any, spec: str = ".3g") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def print_table(entries: list[dict[str, Any]]) -> None:
    cols = ["case", "ours_s", "ref_s", "ratio", "ours_peak_mb", "ref_peak_mb", "mem_ratio", "max_abs_diff",
            "mean_abs_diff"]
    rows = [[_fmt(e.get(c)) if "error" not in e else (e["case"] if c == "case" else "ERR") for c in cols]
            for e in entries]
    widths = [max(len(c), *(len(r[i]) for r in rows)) for i, c in enumerate(cols)]
    print("  ".join(c.ljust(w) for c, w in zip(cols, widths)))
    for r in rows:
        print("  ".join(v.ljust(w) for v, w in zip(r, widths)))
    for e in entries:
        if "error" in e:
            print(f"{e['case']}: {e['error']} {' | '.join(e.get('stderr_tail', [])[-3:])}")
        if "skipped" in e:
            print(f"{e['case']}: skipped: {e['skipped']}")
        for impl, st in e.get("stages", {}).items():
            parts = ", ".join(f"{k} {v:.3f}" for k, v in sorted(st["seconds"].items()))
            print(f"  {e['case']} {impl} stages (s): {parts}")


def _parse_weights(values: list[str] | None) -> dict[int, str]:
    out: dict[int, str] = {}
    for v in values or []:
        if "=" in v:
            c, path = v.split("=", 1)
            out[int(c.lstrip("Cc"))] = path
        else:
            from romnistereo.model import read_official_checkpoint

            _, opts = read_official_checkpoint(v)
            out[int(opts["base_channel"])] = v
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="romni-bench", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", choices=sorted(SIZES), default="synthetic",
                   help="paper: 4 x 768x800 -> 160x640, N=192; synthetic: 4 x 192x200 -> 64x256, N=64")
    p.add_argument("--reference-repo", help="a checkout of HalleyJiang/RomniStereo to compare with (imported at run "
                   "time; needs pip install -e '.[bench]')")
    p.add_argument("--cases", default=DEFAULT_CASES, help=f"comma-separated (default: {DEFAULT_CASES}); any "
                   "infer_C<c>[_bf16] and train_step_C<c>[_light|_cheap|_keepall|_lowmem] works")
    p.add_argument("--json", help="write the entries (one per case) to this file")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per implementation after warm-up (median)")
    p.add_argument("--warmup", type=int, default=1, help="untimed runs first")
    p.add_argument("--iters", type=int, default=12, help="recurrent iterations")
    p.add_argument("--threads", type=int, help="torch threads in the workers (default: torch's default)")
    p.add_argument("--omp-passive", action="store_true", help="OMP_WAIT_POLICY=PASSIVE in the workers even where "
                   "the environment sets another policy (without one it is PASSIVE already, see romnistereo.apps; "
                   "OMP_WAIT_POLICY=ACTIVE measures spinning OpenMP threads)")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--weights", action="append", help="official-format checkpoint(s) (.pth) to load into both, "
                   "as PATH (its base_channel picks the cases) or C=PATH; default: a seeded random init")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stages", action="store_true", help="also time each stage (one extra run per implementation)")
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
    args = build_parser().parse_args(argv)
    if args.worker:
        run_worker(args.worker)
        return 0
    args.weights = _parse_weights(args.weights)
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    for case in cases:
        if case not in ("sweep_grid", "dataloader", "synth_render"):
            try:
                _case_parts(case)
            except StopIteration:
                raise SystemExit(f"unknown case {case!r}") from None
    if args.reference_repo:
        args.reference_repo = str(Path(args.reference_repo).expanduser().resolve())
        import_official(args.reference_repo)  # fail early, with the reason
    env = dict(os.environ)
    if args.omp_passive:
        env["OMP_WAIT_POLICY"] = "PASSIVE"
    src = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = src + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    tmp = tempfile.mkdtemp(prefix="romni-bench-")
    if not args.cache_dir:
        args.cache_dir = os.path.join(tmp, "cache")
    machine = machine_info()
    machine["omp_wait_policy"] = env.get("OMP_WAIT_POLICY")  # the workers' (romnistereo.apps defaults it to PASSIVE)
    command = " ".join(["romni-bench", *(argv if argv is not None else sys.argv[1:])])
    # The JSON file: one entry per case, keyed by the case name (each entry also names the machine and command).
    report: dict[str, Any] = {}
    try:
        for case in cases:
            print(f"[romni-bench] {case} ({args.size}) ...", flush=True)
            entry = run_case(case, args, env, tmp)
            entry["machine"], entry["command"] = machine, command
            report[case] = entry
            if args.json:
                _write_json(args.json, report)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print_table(list(report.values()))
    if args.json:
        _write_json(args.json, report)
        print(f"[romni-bench] wrote {args.json}")
    return 0


def _write_json(path: str, report: dict[str, Any]) -> None:
    def clean(o: Any) -> Any:
        if isinstance(o, float) and not math.isfinite(o):
            return None
        if isinstance(o, dict):
            return {str(k): clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        return o

    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(clean(report), f, indent=1)
    os.replace(tmp, path)


if __name__ == "__main__":
    sys.exit(main())
