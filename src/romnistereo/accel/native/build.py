"""Builds and loads the package's C kernels (``accel/native/*.c``) with the system C compiler.

Why plain C through ctypes: the kernels need only float pointers, so they build in a fraction of a second with
``cc`` (a torch C++ extension compiles torch's headers for minutes and needs ninja), and a ctypes call releases
the GIL, so that a few Python threads split the work between the cores. Callers do not use these handles
directly: :mod:`.ops` wraps every entry point in a checked ``torch.library`` operator (``romni::*``).

The library is built on first use into ``<cache>/native/`` (:func:`romnistereo.geometry.sweep.default_cache_dir`),
named by a digest of the source, the flags and the compiler's version, written to a temporary name and renamed into
place (DDP ranks starting together may build at once; none sees a partial file). Instruction-set flags follow
torch's CPU capability, and the capability is in the name, so nodes of different CPU types sharing one home
directory never load each other's build. The compiler is ``$CC``, else ``cc`` (:func:`default_compiler`). Without
one, or where the build or load fails, the loader warns once per kernel family and returns ``None``: the
availability checks of :mod:`.ops` then say False and callers take their reference path (same results up to
rounding).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import threading
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import torch

from romnistereo.atomic import atomic_write
from romnistereo.geometry.sweep import default_cache_dir

SOURCE_DIR = Path(__file__).resolve().parent
_lock = threading.Lock()


class NativeBuildError(RuntimeError):
    """The C compiler is missing or failed on one of the package's kernels."""


def default_compiler() -> str:
    """The C compiler the kernels are built with: ``$CC``, else ``cc`` (a name on PATH or a path)."""
    return os.environ.get("CC") or "cc"


def compiler_flags() -> list[str]:
    """Optimisation and instruction-set flags for this machine (AVX2 + FMA where torch runs its AVX2 kernels)."""
    flags = ["-O3", "-std=c99", "-fPIC", "-shared", "-fno-strict-aliasing"]
    capability = torch.backends.cpu.get_cpu_capability()
    if platform.machine().lower() in ("x86_64", "amd64") and capability in ("AVX2", "AVX512"):
        flags += ["-mavx2", "-mfma"]
    return flags


def build_library(name: str, cache_dir: str | Path | None = None, compiler: str | None = None) -> Path:
    """``SOURCE_DIR/<name>.c`` compiled into a shared library under ``cache_dir/native`` (reused when it exists);
    returns its path. ``compiler``: default :func:`default_compiler`. Raises :class:`NativeBuildError`."""
    source = SOURCE_DIR / f"{name}.c"
    cc = compiler or default_compiler()
    exe = shutil.which(cc)
    if exe is None:
        raise NativeBuildError(f"no C compiler {cc!r} on PATH to build {source.name}: install gcc or clang, or set "
                               "CC to one")
    flags = compiler_flags()
    try:
        version = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=60).stdout
    except (OSError, subprocess.SubprocessError) as err:
        raise NativeBuildError(f"C compiler {exe} does not run ({err}); set CC to a working one") from err
    digest = hashlib.sha256("\0".join([source.read_text(), " ".join(flags), version]).encode()).hexdigest()[:16]
    capability = torch.backends.cpu.get_cpu_capability().lower()
    out_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    out_dir = out_dir / "native"
    target = out_dir / f"{name}-{platform.machine()}-{capability}-{digest}.so"
    if target.exists():
        return target
    with atomic_write(target) as tmp:
        done = subprocess.run([exe, *flags, "-o", str(tmp), str(source)], capture_output=True, text=True, timeout=300)
        if done.returncode != 0:
            raise NativeBuildError(f"{exe} failed on {source} (exit {done.returncode}):\n{done.stderr[-2000:]}")
    return target


@dataclass(frozen=True)
class WinogradKernels:
    """The F(6x6, 3x3) weight-gradient tile transforms of ``winograd.c`` (see its comments for the layouts)."""

    input_tiles: ctypes._CFuncPtr
    grad_tiles: ctypes._CFuncPtr


@dataclass(frozen=True)
class CorrKernels:
    """The correlation pyramid's lookup and its gradient, ``corr.c`` (see its comments for the layouts)."""

    lookup: ctypes._CFuncPtr
    lookup_backward: ctypes._CFuncPtr


def _signature(fn: ctypes._CFuncPtr, restype: type | None, *argtypes: type) -> ctypes._CFuncPtr:
    fn.argtypes = list(argtypes)
    fn.restype = restype
    return fn


def _load_winograd() -> WinogradKernels:
    lib = ctypes.CDLL(str(build_library("winograd")))
    long_, ptr = ctypes.c_long, ctypes.c_void_p
    int_ = ctypes.c_int
    return WinogradKernels(_signature(lib.romni_winograd_input_tiles, int_, ptr, *[long_] * 11, ptr),
                           _signature(lib.romni_winograd_grad_tiles, int_, ptr, *[long_] * 9, ptr))


def _load_corr() -> CorrKernels:
    lib = ctypes.CDLL(str(build_library("corr")))
    long_, ptr = ctypes.c_long, ctypes.c_void_p
    args = (ptr, ptr, long_, long_, long_, long_, ptr, ptr, long_, long_, long_, ptr)
    return CorrKernels(_signature(lib.romni_corr_lookup, None, *args),
                       _signature(lib.romni_corr_lookup_backward, None, *args))


@dataclass(frozen=True)
class VolumeKernels:
    """The fused backward pass of an opposite adaptive blend, ``volumes.c`` (see its comments)."""

    blend_backward: ctypes._CFuncPtr

    max_channels: int = 256


def _load_volumes() -> VolumeKernels:
    lib = ctypes.CDLL(str(build_library("volumes")))
    long_, ptr = ctypes.c_long, ctypes.c_void_p
    return VolumeKernels(_signature(lib.romni_blend_backward, None, *[ptr] * 7, long_, ctypes.c_float, long_, long_,
                                    ctypes.c_int, ptr, ptr, ptr))


@dataclass(frozen=True)
class SmallConvKernels:
    """The 4 -> 4 channel 3x3 convs of ``smallconv.c``: forward (also the input gradient) and weight gradient.
    ``vectorised``: built with AVX2 + FMA (the scalar build is correct but slower than oneDNN)."""

    forward: ctypes._CFuncPtr
    weight_grad: ctypes._CFuncPtr
    vectorised: bool


def _load_smallconv() -> SmallConvKernels:
    lib = ctypes.CDLL(str(build_library("smallconv")))
    long_, ptr = ctypes.c_long, ctypes.c_void_p
    return SmallConvKernels(_signature(lib.romni_smallconv_forward, None, ptr, ptr, ptr, *[long_] * 6, ptr),
                            _signature(lib.romni_smallconv_weight_grad, None, ptr, ptr, *[long_] * 6, ptr),
                            bool(_signature(lib.romni_smallconv_vectorised, ctypes.c_int)()))


_loaded: dict[str, object] = {}


_failures: dict[str, str] = {}


def _kernels(name: str, load: Callable[[], object]) -> object:
    """``load()`` once per process; ``None`` where impossible (one warning per kernel family, naming the cause)."""
    try:
        return _loaded[name]
    except KeyError:
        pass
    with _lock:
        if name not in _loaded:
            try:
                _loaded[name] = load()
            except (NativeBuildError, OSError, AttributeError) as err:
                _failures[name] = str(err)
                warnings.warn(f"romnistereo's C kernels ({name}.c) are unavailable, using the reference path: {err}",
                              RuntimeWarning, stacklevel=4)
                _loaded[name] = None
    return _loaded[name]


def failure(name: str) -> str | None:
    """Why kernel family ``name`` (``"corr"``, ``"volumes"``, ``"smallconv"``, ``"winograd"``) did not load, or
    ``None`` (loaded, or not tried yet)."""
    return _failures.get(name)


def forget_loaded() -> None:
    """Forget every loaded or failed kernel family: the next use builds and loads again (after CC changed)."""
    with _lock:
        _loaded.clear()
        _failures.clear()


def winograd_kernels() -> WinogradKernels | None:
    """The Winograd tile kernels, built and loaded on the first call (``None``: use the reference path)."""
    return _kernels("winograd", _load_winograd)  # type: ignore[return-value]


def volume_kernels() -> VolumeKernels | None:
    """The blend backward kernel, built and loaded on the first call (``None``: use the reference path)."""
    return _kernels("volumes", _load_volumes)  # type: ignore[return-value]


def smallconv_kernels() -> SmallConvKernels | None:
    """The 4-channel 3x3 conv kernels, built and loaded on the first call (``None``: impossible here; use oneDNN).
    Check ``vectorised`` before preferring them to oneDNN."""
    return _kernels("smallconv", _load_smallconv)  # type: ignore[return-value]


def corr_kernels() -> CorrKernels | None:
    """The correlation lookup kernels, built and loaded on the first call (``None``: use the reference path)."""
    return _kernels("corr", _load_corr)  # type: ignore[return-value]


@functools.lru_cache(maxsize=4)
def thread_pool(workers: int) -> ThreadPoolExecutor:
    """A pool of ``workers`` threads for splitting a kernel's work (ctypes calls release the GIL)."""
    return ThreadPoolExecutor(max_workers=workers, thread_name_prefix="romni-native")


# A forked child (a DataLoader worker) has none of the parent's pool threads: it starts its own pools.
os.register_at_fork(after_in_child=thread_pool.cache_clear)


R = TypeVar("R")


def run_parts(part: Callable[[int, int], R], items: int) -> list[R]:
    """``part(k, n)`` for k = 0 .. n-1 in parallel, n = torch's intra-op thread count (at most ``items``, at least
    1); the k-th part takes its :func:`share` of the items."""
    workers = max(1, min(torch.get_num_threads(), items))
    if workers == 1:
        return [part(0, 1)]
    return list(thread_pool(workers).map(part, range(workers), [workers] * workers))


def share(items: int, k: int, n: int) -> tuple[int, int]:
    """The k-th of n contiguous, near-equal ranges of ``items``: (first, end)."""
    return items * k // n, items * (k + 1) // n
