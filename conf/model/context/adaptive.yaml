# Adaptive context (official): the reference volume sampled at the current estimate.
# Its lookup edge behaviour is the model-level flag model.zero_beyond_last_plane.
_target_: romnistereo.model.AdaptiveContext
_partial_: true              # RomniStereo passes channels, hidden_channels, zero_beyond_last_plane
