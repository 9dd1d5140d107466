# @package _global_
# Ablation row 2 (paper Table III): all-weighting, a softmax over the four spherical volumes.
defaults:
  - override /model/volume_generator: all_weighting
variant: all_weighting
