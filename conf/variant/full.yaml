# @package _global_
# Ablation row 5 (paper Table III): the full model = the model defaults (opposite adaptive weighting with grid
# embedding, adaptive context). `variant` names the row in the saved run config (romni-report reads it).
variant: full
