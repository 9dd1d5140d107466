# @package _global_
# The main job, `romni-train` with no arguments: the full model (C = 4) on the synthetic OmniThings default, on the
# CPU, within 10 minutes on 2 cores (rendering the synthetic sets on first use included), then tested on the
# synthetic OmniThings, OmniHouse and Sunny test sets. Any other experiment= replaces this one.
#
# CPU-sized: the synthetic presets at 1/8 of the urban rig (96x100 fisheyes -> 32x128 panorama, N = 32) and 6
# recurrent iterations, so ~3.2 steps/s fit ~1100 steps into 6 minutes. At the 1/4 default size (64x256, N = 64,
# 12 iterations) only ~250 steps fit and the model stays at the constant predictor's error. What was tried and
# measured is in the README ("The main job").
defaults:
  - override /data: synthetic_main   # 1/8 size (conf/data/synthetic_main.yaml); data=NAME replaces it
task_name: train
model:
  iters: 6                   # train and test: a model trained with 6 iterations diverges when run for 12
module:
  lr: 2.0e-3                 # measured best of 2e-3 / 4e-3 (and 5e-4 at the 1/4 size) for this budget
trainer:
  # Training ends by time, not by epochs: the one-cycle schedule is laid out over 100 epochs so the rate stays
  # near its peak for the ~16 epochs that fit; annealing it over those 16 epochs measured worse (MAE 24.0 vs 18.1).
  max_epochs: 100
  max_time: "00:00:06:00"
  val_check_interval: null
  check_val_every_n_epoch: 5
