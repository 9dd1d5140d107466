# @package _global_
# Paper recipe, stage 1: train on OmniThings for 30 epochs, test on all five datasets. The official training's
# fp16 autocast with a gradient scaler (CUDA only; precision=fp32 or bf16 overrides it, recorded as a deviation).
defaults:
  - override /data: omnithings
  - override /trainer: gpu
task_name: pretrain
stage: pretrain
precision: fp16-mixed
trainer:
  max_epochs: 30
