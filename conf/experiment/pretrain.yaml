# @package _global_
# Paper recipe, stage 1: train on OmniThings for 30 epochs, test on all five datasets.
defaults:
  - override /data: omnithings
  - override /trainer: gpu
task_name: pretrain
stage: pretrain
trainer:
  max_epochs: 30
