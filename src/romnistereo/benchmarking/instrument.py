"""Where a run's time goes: stage times read from ``torch.profiler`` ranges, each stage's FLOPs and bytes moved,
and this machine's conv rate and copy bandwidth (what turns those counts into floors).

Our network marks its stages itself with ``torch.profiler.record_function`` ranges named ``romni.*`` and its C
kernels are ``romni::*`` custom ops; the official network is given the same ranges from outside, by wrapping its
modules' ``forward`` and its public methods for the duration of one run (:func:`official_stage_labels`). A
stage's time is the wall time of its ranges on the CPU (for a range nested in one of the same stage, the outer one
only), so it includes the profiler's small per-op cost; on CUDA it is the time to launch the stage's work.
``kernel.*`` entries (the C kernels, NNPACK's convs) overlap the stages they run in, and each other; ``backward``
and ``optimizer`` (training steps) overlap the kernels. The FLOP counts know torch's convs and matmuls only: a
custom op's arithmetic is not in them.
"""

from __future__ import annotations

import contextlib
import functools
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator
from typing import Any

#: Our network's range labels and the stage names the output has always used for them. Other ``romni.X`` labels
#: (the official network's ``romni.sweep``, ``romni.volume_gen``, ``romni.corr_pyramid``) are stage ``X``.
LABEL_STAGES: dict[str, str] = {
    "romni.encoder": "encoder",
    "romni.cost_volume": "sweep+volume_gen+corr",
    "romni.corr_lookup": "corr_lookup",
    "romni.context": "context",
    "romni.update": "update",
    "romni.update.motion_encoder": "update.motion_encoder",
    "romni.update.gru": "update.gru",
    "romni.update.heads": "update.heads",
    "romni.upsample": "upsample",
}
#: Profiler op events reported as kernels, beside every ``romni::<name>`` custom op (``kernel.<name>``).
KERNEL_EVENTS: dict[str, str] = {"aten::_nnpack_spatial_convolution": "kernel.nnpack"}
#: Events of a training step outside the network's ranges, by name prefix: the autograd engine's nodes (a
#: forward recomputed during the backward is in both) and the optimizer's step.
PREFIX_STAGES: tuple[tuple[str, str], ...] = (("autograd::engine::evaluate_function:", "backward"),
                                              ("Optimizer.step#", "optimizer"))
#: Ranges the official network is given (attribute paths from the network), with our labels' names.
OFFICIAL_LABELS: tuple[tuple[str, str], ...] = (
    ("encoder.forward", "romni.encoder"),
    ("spherical_sweep", "romni.sweep"),
    ("volume_gen.forward", "romni.volume_gen"),
    ("volume_sample", "romni.context"),
    ("state_conv.forward", "romni.context"),
    ("update_block.forward", "romni.update"),
    ("update_block.encoder.forward", "romni.update.motion_encoder"),
    ("update_block.gru.forward", "romni.update.gru"),
    ("update_block.depth_head.forward", "romni.update.heads"),
    ("update_block.mask.forward", "romni.update.heads"),
    ("upsample_invdepth_idx", "romni.upsample"),
)
#: The official correlation block is a plain class built in every forward: its methods get the ranges.
OFFICIAL_CORR_LABELS: tuple[tuple[str, str], ...] = (("__init__", "romni.corr_pyramid"),
                                                     ("__call__", "romni.corr_lookup"))
# Per-op ranges of the op counter; not a stage (no ``romni`` prefix).
_OP_MARKER = "bench.op:"


@functools.lru_cache(maxsize=None)
def stage_of(name: str) -> str | None:
    """The stage a profiler event of this name is timed as, or None (an op or range of no stage)."""
    if name in LABEL_STAGES:
        return LABEL_STAGES[name]
    if name in KERNEL_EVENTS:
        return KERNEL_EVENTS[name]
    if name.startswith("romni::"):
        return "kernel." + name[len("romni::"):]
    for prefix, stage in PREFIX_STAGES:
        if name.startswith(prefix):
            return stage
    if name.startswith("romni.") and len(name) > len("romni."):
        return name[len("romni."):]
    return None


def _cpu_events(events: Iterable[Any]) -> Iterator[Any]:
    from torch.autograd import DeviceType

    for e in events:
        if e.device_type == DeviceType.CPU and not e.is_async:
            yield e


def _ancestor_stages(event: Any) -> Iterator[str]:
    parent = event.cpu_parent
    while parent is not None:
        stage = stage_of(parent.name)
        if stage is not None:
            yield stage
        parent = parent.cpu_parent


def stage_seconds(events: Iterable[Any]) -> dict[str, float]:
    """Seconds per stage of a profiler's events (``prof.events()``): each stage's outermost ranges, summed."""
    seconds: dict[str, float] = defaultdict(float)
    for e in _cpu_events(events):
        stage = stage_of(e.name)
        if stage is not None and stage not in _ancestor_stages(e):
            seconds[stage] += e.time_range.elapsed_us() / 1e6
    return dict(seconds)


def profile_stages(fn: Callable[[], Any]) -> dict[str, float]:
    """Run ``fn`` once under ``torch.profiler`` (CPU events) and return its seconds per stage."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    return stage_seconds(prof.events())


def _nnpack_flop(x_shape: Any, w_shape: Any, *args: Any, out_shape: Any = None, **kwargs: Any) -> int:
    # FlopCounterMode passes shapes (its shape_wrapper), the output's as ``out_shape``.
    from torch.utils.flop_counter import conv_flop_count

    return conv_flop_count(list(x_shape), list(w_shape), list(out_shape), transposed=False)


def _tensors(tree: Any) -> Iterator[Any]:
    """The leaves of an op's (args, kwargs, out): nested tuples, lists and dicts."""
    if isinstance(tree, tuple | list):
        for item in tree:
            yield from _tensors(item)
    elif isinstance(tree, dict):
        for item in tree.values():
            yield from _tensors(item)
    else:
        yield tree


def _tensor_bytes(tree: Any) -> int:
    import torch

    seen: set[int] = set()
    total = 0
    for t in _tensors(tree):
        if isinstance(t, torch.Tensor) and not t.is_sparse and t.layout == torch.strided and id(t) not in seen:
            seen.add(id(t))
            total += t.numel() * t.element_size()
    return total


def count_stage_ops(fn: Callable[[], Any]) -> tuple[dict[str, float], dict[str, float]]:
    """FLOPs (torch's FlopCounterMode formulas: convs, matmuls; NNPACK's convs too) and bytes moved (every aten
    op's distinct input and output tensors, once each: what eager execution reads and writes) per stage, of one
    run of ``fn``. An op counts toward every stage whose range it is in. Slow: every op goes through Python."""
    from torch.profiler import ProfilerActivity, profile, record_function
    from torch.utils._python_dispatch import TorchDispatchMode  # the one op-level hook torch has
    from torch.utils.flop_counter import FlopCounterMode

    from romnistereo.accel.fastconv import nnpack_op

    per_op: dict[int, tuple[int, int]] = {}
    flop_mode = FlopCounterMode(display=False, custom_mapping={nnpack_op(): _nnpack_flop})

    class _PerOp(TorchDispatchMode):
        # Each op in a range of its own, so that the profiler's tree says which stages it ran in.
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # noqa: ANN001, ANN204
            index = len(per_op)
            per_op[index] = (0, 0)
            before = flop_mode.get_total_flops()
            with record_function(f"{_OP_MARKER}{index}"):
                out = func(*args, **(kwargs or {}))
            per_op[index] = (flop_mode.get_total_flops() - before, _tensor_bytes((args, kwargs, out)))
            return out

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        with flop_mode, _PerOp():
            fn()
    flops: dict[str, float] = defaultdict(float)
    nbytes: dict[str, float] = defaultdict(float)
    for e in _cpu_events(prof.events()):
        if not e.name.startswith(_OP_MARKER):
            continue
        op_flops, op_bytes = per_op[int(e.name[len(_OP_MARKER):])]
        for stage in set(_ancestor_stages(e)):
            flops[stage] += op_flops
            nbytes[stage] += op_bytes
    return dict(flops), dict(nbytes)


def _labelled(fn: Callable[..., Any], label: str) -> Callable[..., Any]:
    from torch.profiler import record_function

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with record_function(label):
            return fn(*args, **kwargs)

    return wrapper


@contextlib.contextmanager
def official_stage_labels(net: Any, corr_block: type | None = None) -> Iterator[None]:
    """While active, the official network's stages run in ``romni.*`` ranges (:data:`OFFICIAL_LABELS`): its
    modules' ``forward`` and its public methods are wrapped on the instances, ``corr_block``'s methods (default:
    the imported ``module.corr.CorrBlock1D``) on the class. Everything is as it was afterwards."""
    if corr_block is None:
        from romnistereo.benchmarking.official import official_module

        corr_block = official_module("module.corr").CorrBlock1D
    undo: list[tuple[Any, str, bool, Any]] = []

    def wrap(owner: Any, name: str, label: str) -> None:
        had = name in vars(owner)
        undo.append((owner, name, had, vars(owner)[name] if had else None))
        setattr(owner, name, _labelled(getattr(owner, name), label))

    try:
        for path, label in OFFICIAL_LABELS:
            *parents, name = path.split(".")
            wrap(functools.reduce(getattr, parents, net), name, label)
        for name, label in OFFICIAL_CORR_LABELS:
            wrap(corr_block, name, label)
        yield
    finally:
        for owner, name, had, raw in reversed(undo):
            if had:
                setattr(owner, name, raw)
            else:
                delattr(owner, name)


def measure_rates() -> dict[str, float]:
    """This machine's fp32 3x3 conv rate (128 -> 127 channels at 80 x 320, oneDNN and NNPACK Winograd), bf16 conv
    rate and copy bandwidth (a 256 MB clone), for the stage floors."""
    import torch
    import torch.nn.functional as F

    from romnistereo.accel import fastconv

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
        # NNPACK through the acceleration's own guarded entry (its private bindings stay inside accel/).
        if fastconv.would_use_winograd(x, w):
            rates["winograd_gflops"] = flops / best(lambda: fastconv.conv2d(x, w, None, 1)) / 1e9
        big = torch.empty(64 << 20)
        big.fill_(1.0)
        rates["copy_gbps"] = 2 * big.numel() * 4 / best(lambda: big.clone(), 3) / 1e9
        # bf16 channels-last, what autocast runs
        xb = x.to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
        wb = w.to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
        rates["bf16_conv_gflops"] = flops / best(lambda: F.conv2d(xb, wb, padding=1), 2) / 1e9
    return rates
