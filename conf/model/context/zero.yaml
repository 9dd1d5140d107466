# Fixed zero context map and zero initial hidden state (ablation row 4: w/o adaptive context).
_target_: romnistereo.model.ZeroContext
_partial_: true              # RomniStereo passes channels, hidden_channels (zero_beyond_last_plane unused)
