# @package _global_
# Ablation row 1 (paper Table III): opposite interleaving of OmniMVS instead of adaptive weighting.
defaults:
  - override /model/volume_generator: interleaving
variant: interleaving
