"""Lightning training: the LightningModule, callbacks, checkpoint I/O, lineage records and one training run
(:mod:`romnistereo.training.run`)."""

from romnistereo.training.module import NonFiniteLossError, RomniStereoModule

__all__ = ["NonFiniteLossError", "RomniStereoModule"]
