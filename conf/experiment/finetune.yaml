# @package _global_
# Paper recipe, stage 2: fine-tune on OmniHouse + Sunny for 15 epochs from a pretrain run (weights only),
# test on all five. init_from: a checkpoint, a run folder, or latest:<task_name> (the newest finished run).
defaults:
  - override /data: omnihouse_sunny
  - override /trainer: gpu
task_name: finetune
stage: finetune
init_from: latest:pretrain
trainer:
  max_epochs: 15
