# @package _global_
# Data parallel as close to the official one-GPU training as DDP gets (README, "Scale out"): trainer=ddp with every
# rank's BatchNorm on its own frame (no sync: the official batch of 1 normalises each frame by its own statistics)
# and the peak rate scaled by sqrt(global batch), the square-root rule for Adam-type optimisers (module.lr stays
# the paper's 5e-4 for one frame per step). The one-cycle spans the run's own, fewer, steps. The run still records
# the deviations batch and world size, and recipe.scaling the rule and rate it ran with.
defaults:
  - ddp@trainer
trainer:
  sync_batchnorm: false
module:
  lr_scaling: sqrt
