# @package _global_
# The finetune stage on the synthetic stand-ins of OmniHouse + Sunny, from the newest synthetic_pretrain run:
# profile=synthetic's size and finetune choices (conf/profile/synthetic.yaml says why each).
defaults:
  - override /data: synthetic_omnihouse_sunny   # 1/8 size, as synthetic_pretrain
  - override /trainer: cpu
task_name: synthetic_finetune
stage: finetune
init_from: latest:synthetic_pretrain
model:
  iters: 6
  recompute: none
  encoder_centred_init: true    # as the parent (the weights replace the init; kept so the configs agree)
module:
  lr: 1.4e-3
  schedule_steps: 7000          # near its peak rate for the whole run
  pct_start: 0.01               # a fine-tune starts from a trained network: the paper's warm-up
trainer:
  max_epochs: -1
  max_steps: 500
  check_val_every_n_epoch: 5
