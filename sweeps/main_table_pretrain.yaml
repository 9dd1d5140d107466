# Paper Table IV (main comparison), stage 1 of 2: the full model at C in {4, 8, 32, 64}, trained on OmniThings for
# 30 epochs, tested on all five datasets. Run this sweep first, then main_table_finetune (which starts from these runs).
#   romni-train -m --config-dir sweeps --config-name main_table_pretrain [profile=synthetic]
# One task per C (main_table_pretrain_C<C>) so that a finetune job finds its parent by latest:<task>.
defaults:
  - train
  - override /experiment: pretrain
  - _self_

task_name: main_table_pretrain_C${model.base_channel}
stage: pretrain
group: main_table
run_name: main_table-${stage}-C${model.base_channel}
tags: [main_table, "${variant}", "C=${model.base_channel}", "${stage}"]

data:
  train_sets: [omnithings]
  test_sets: [omnithings, omnihouse, sunny, cloudy, sunset]

hydra:
  sweeper:
    params:
      model.base_channel: 4,8,32,64
