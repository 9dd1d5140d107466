"""Optional speed paths for the reference network in :mod:`romnistereo.model`, applied from outside it.

    from romnistereo.accel import accelerate
    applied = accelerate(model, backend="auto", device=torch.device("cpu"))   # -> list of acceleration names

``backend='reference'`` applies none (and undoes earlier ones); ``'auto'`` every registered acceleration that
supports the device and dtype, on every module it was written for (exact types, no hooks it would bypass; the
others are logged and listed by ``refused_accelerations``). The network's code in :mod:`romnistereo.model` never
imports this package.

The training-memory levels of ``model.recompute`` are applied the same way, from outside the network:
:func:`romnistereo.accel.recompute.recompute` (``recompute(model, "light")``).
"""

from romnistereo.accel.registry import (
    BACKENDS,
    Acceleration,
    accelerate,
    applied_accelerations,
    native_bf16_cpu,
    refused_accelerations,
    registered,
)

__all__ = ["BACKENDS", "Acceleration", "accelerate", "applied_accelerations", "native_bf16_cpu",
           "refused_accelerations", "registered"]
