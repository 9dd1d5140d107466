# @package _global_
# The pretrain stage on the synthetic presets, CPU-sized: profile=synthetic's data and choices (conf/profile/
# synthetic.yaml says why each), over fewer steps (a few minutes on one core).
defaults:
  - override /data: synthetic_main   # 1/8 of the urban rig: 96x100 fisheyes -> 32x128 panorama, N = 32
  - override /trainer: cpu
task_name: synthetic_pretrain
stage: pretrain
model:
  iters: 6
  recompute: none
  encoder_centred_init: true
module:
  lr: 1.4e-3
  schedule_steps: 7000          # near its peak rate for the whole run
  pct_start: 0.05               # 350 steps of warm-up: over the paper's 1 % some seeds saturate the ConvGRU's gates
trainer:
  max_epochs: -1
  max_steps: 1000
  check_val_every_n_epoch: 5
