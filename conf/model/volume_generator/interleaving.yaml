# Opposite interleaving of OmniMVS: fixed column masks, no parameters (ablation row 1).
_target_: romnistereo.model.Interleaving
_partial_: true              # RomniStereo calls it with channels=base_channel (ignored)
