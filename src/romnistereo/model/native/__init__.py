"""Small C kernels for CPU hot spots that no library covers, built on first use (see :mod:`.build`)."""

from romnistereo.model.native.build import (
    NativeBuildError,
    WinogradKernels,
    build_library,
    native_enabled,
    set_native,
    thread_pool,
    winograd_kernels,
)

__all__ = ["NativeBuildError", "WinogradKernels", "build_library", "native_enabled", "set_native", "thread_pool",
           "winograd_kernels"]
