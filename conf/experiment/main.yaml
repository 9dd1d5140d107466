# @package _global_
# The main job, `romni-train` with no arguments: the full model (RomniStereo_8: C = 8) on the synthetic OmniThings
# default, on the CPU, within 10 minutes on 2 cores (rendering the synthetic sets on first use included), then tested
# on the synthetic OmniThings, OmniHouse and Sunny test sets. Any other experiment= replaces this one.
#
# CPU-sized: the synthetic presets at 1/8 of the urban rig (96x100 fisheyes -> 32x128 panorama, N = 32) and 6
# recurrent iterations, so ~1050-1200 steps fit into 6.5 minutes. At the 1/4 default size (64x256, N = 64, 12 iterations)
# only ~250 steps fit and the model stays at the constant predictor's error. C = 8 rather than the smallest C = 4:
# fewer steps fit (~2.5 vs ~3.2 a second) but its 8-channel features learn to match sooner (OmniThings MAE 0.44
# vs 0.53 of the constant predictor in this budget, at lr 2e-3). What was tried and measured is in the README
# ("The main job").
defaults:
  - override /data: synthetic_main   # 1/8 size (conf/data/synthetic_main.yaml); data=NAME replaces it
task_name: train
model:
  base_channel: 8
  iters: 6                   # train and test: a model trained with 6 iterations diverges when run for 12
module:
  # Measured for this budget (C = 8, generator 1.3): 1e-3 learns to match late (0.74 of the constant predictor),
  # 1.4e-3 best (0.42), 2e-3 0.44-0.48, 3e-3 never (1.26).
  lr: 1.4e-3
trainer:
  # Training ends by time, not by epochs: the one-cycle schedule is laid out over 100 epochs so the rate stays
  # near its peak for the ~14 epochs that fit; annealing it over those epochs measured worse (MAE 24.0 vs 18.1 with
  # generator 1.2).
  max_epochs: 100
  max_time: "00:00:06:30"   # + ~50 s rendering on first use + ~20 s testing
  val_check_interval: null
  check_val_every_n_epoch: 5
