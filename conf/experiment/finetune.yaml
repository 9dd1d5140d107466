# @package _global_
# Paper recipe, stage 2: fine-tune on OmniHouse + Sunny for 15 epochs from a pretrain run (weights only),
# test on all five. init_from: a checkpoint, a run folder, or latest:<task_name> (the newest finished run).
# As the official training: fp16 autocast with a gradient scaler (CUDA only; precision=fp32 or bf16 overrides it)
# and every training frame swept with the first train set's grids (data.shared_grids=null: each set's own); either
# override is recorded as a deviation.
defaults:
  - override /data: omnihouse_sunny
  - override /trainer: gpu
task_name: finetune
stage: finetune
init_from: latest:pretrain
precision: fp16-mixed
data:
  shared_grids: first
trainer:
  max_epochs: 15
