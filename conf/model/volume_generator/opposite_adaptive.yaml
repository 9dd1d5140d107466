# Opposite adaptive weighting (paper Eq. 3); with grid embedding = the official full model.
_target_: romnistereo.model.OppositeAdaptive
_partial_: true              # RomniStereo calls it with channels=base_channel
grid_embedding: true
