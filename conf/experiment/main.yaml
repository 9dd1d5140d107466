# @package _global_
# The main job, `romni-train` with no arguments: the full model (RomniStereo_4: C = 4) on the synthetic OmniThings
# default, on the CPU, within 10 minutes on 2 cores (rendering the synthetic sets on first use included), then tested
# on the synthetic OmniThings, OmniHouse and Sunny test sets. Any other experiment= replaces this one.
#
# CPU-sized: the synthetic presets at 1/8 of the urban rig (96x100 fisheyes -> 32x128 panorama, N = 32) and 6
# recurrent iterations, so that enough steps fit into 6.5 minutes for the model to learn to match; at the 1/4 default
# size (64x256, N = 64, 12 iterations) too few steps fit and the model stays at the constant predictor's error.
# C = 4, the smallest of the paper: at this size a step of C = 8 takes as long, but in this budget C = 4 starts
# matching sooner (BENCHMARKS.md, "Synthetic ablation budget"). The result: README, "Current results".
defaults:
  - override /data: synthetic_main   # 1/8 size (conf/data/synthetic_main.yaml); data=NAME replaces it
task_name: train
model:
  base_channel: 4
  iters: 6                   # train and test: a model trained with 6 iterations diverges when run for 12
module:
  # For this budget: a lower rate starts to match too late in the 6.5 minutes, a much higher one may never.
  lr: 1.4e-3
  # Reached over ~345 steps: over the paper's 1 % (~70 steps) some seeds saturate the ConvGRU's gates and never
  # learn (BENCHMARKS.md, "Synthetic ablation budget").
  pct_start: 0.05
# The CPU main job: a step lasts a fraction of a second, so its crash-safe save comes more often.
checkpoint_every_n_steps: 50
trainer:
  # Training ends by time, not by epochs: the one-cycle schedule is laid out over 100 epochs so that the rate stays
  # near its peak for the epochs that fit (annealing it within them trains less far in this budget).
  max_epochs: 100
  max_time: "00:00:06:30"   # + ~50 s rendering on first use + ~20 s testing
  val_check_interval: null
  check_val_every_n_epoch: 5
