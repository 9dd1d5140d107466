# @package _global_
# Ablation row 3 (paper Table III): opposite adaptive weighting without the image-coordinate grid embedding.
defaults:
  - override /model/volume_generator: opposite_adaptive
variant: no_grid_embedding
model:
  volume_generator:
    grid_embedding: false
