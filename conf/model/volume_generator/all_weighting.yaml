# All-weighting: softmax over the four spherical volumes (ablation row 2).
_target_: romnistereo.model.AllWeighting
_partial_: true              # RomniStereo calls it with channels=base_channel
grid_embedding: false
