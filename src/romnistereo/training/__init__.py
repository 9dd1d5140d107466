"""Lightning training: the LightningModule, callbacks, checkpoint I/O and lineage records."""

from romnistereo.training.module import NonFiniteLossError, RomniStereoModule

__all__ = ["NonFiniteLossError", "RomniStereoModule"]
