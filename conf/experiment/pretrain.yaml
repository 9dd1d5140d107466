# @package _global_
# Paper recipe, stage 1: train on OmniThings for 30 epochs, test on all five datasets.
defaults:
  - override /data: omnithings
  - override /trainer: gpu
task_name: pretrain
stage: pretrain
# The official training's fp16 autocast with a gradient scaler (CUDA); precision=fp32 for full precision.
precision: fp16-mixed
trainer:
  max_epochs: 30
