# @package _global_
# Ablation row 4 (paper Table III): the full model with a fixed zero context (w/o adaptive context).
defaults:
  - override /model/context: zero
variant: zero_context
