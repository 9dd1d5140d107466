# @package _global_
# The pretrain stage on the embedded synthetic default, CPU-sized.
defaults:
  - override /data: synthetic
  - override /trainer: cpu
task_name: synthetic_pretrain
stage: pretrain
trainer:
  max_epochs: 4
