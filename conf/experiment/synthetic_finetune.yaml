# @package _global_
# The finetune stage on the synthetic stand-ins of OmniHouse + Sunny, from the newest synthetic_pretrain run.
defaults:
  - override /data: synthetic_omnihouse_sunny
  - override /trainer: cpu
task_name: synthetic_finetune
stage: finetune
init_from: latest:synthetic_pretrain
trainer:
  max_epochs: 2
