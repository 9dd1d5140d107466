"""Small C kernels for CPU hot spots that no library covers: built on first use (:mod:`.build`), called as checked
``torch.library`` operators ``romni::*`` (:mod:`.ops`)."""

from romnistereo.accel.native.build import (
    CorrKernels,
    NativeBuildError,
    SmallConvKernels,
    VolumeKernels,
    WinogradKernels,
    build_library,
    corr_kernels,
    default_compiler,
    forget_loaded,
    run_parts,
    share,
    smallconv_kernels,
    thread_pool,
    volume_kernels,
    winograd_kernels,
)
from romnistereo.accel.native.ops import (
    blend_available,
    blend_backward,
    corr_available,
    corr_lookup,
    corr_lookup_backward_,
    smallconv3x3,
    smallconv3x3_weight_grad,
    smallconv_available,
    winograd_available,
    winograd_tiles_,
)

__all__ = ["CorrKernels", "NativeBuildError", "SmallConvKernels", "VolumeKernels", "WinogradKernels",
           "blend_available", "blend_backward", "build_library", "corr_available", "corr_kernels", "corr_lookup",
           "corr_lookup_backward_", "default_compiler", "forget_loaded", "run_parts", "share", "smallconv3x3",
           "smallconv3x3_weight_grad", "smallconv_available", "smallconv_kernels", "thread_pool",
           "volume_kernels", "winograd_available", "winograd_kernels", "winograd_tiles_"]
