"""Small C kernels for CPU hot spots that no library covers, built on first use (see :mod:`.build`)."""

from romnistereo.accel.native.build import (
    CorrKernels,
    NativeBuildError,
    SmallConvKernels,
    VolumeKernels,
    WinogradKernels,
    build_library,
    corr_kernels,
    native_enabled,
    run_parts,
    set_native,
    share,
    smallconv_kernels,
    thread_pool,
    volume_kernels,
    winograd_kernels,
)

__all__ = ["CorrKernels", "NativeBuildError", "SmallConvKernels", "VolumeKernels", "WinogradKernels", "build_library",
           "corr_kernels", "native_enabled", "run_parts", "set_native", "share", "smallconv_kernels", "thread_pool",
           "volume_kernels", "winograd_kernels"]
