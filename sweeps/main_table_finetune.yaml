# Paper Table IV (main comparison), stage 2 of 2: fine-tune each C of main_table_pretrain on OmniHouse + Sunny for
# 15 epochs (weights only, fresh schedule), tested on all five datasets. Run after main_table_pretrain has finished:
#   romni-train -m --config-dir sweeps --config-name main_table_finetune [profile=synthetic]
# Every job starts from the newest finished run of main_table_pretrain_C<its C> with its seed (latest:<task>:seed=<n>),
# so that seed=0,1,2 pairs each finetune with its own pretrain; a job whose parent
# does not exist (yet) stops at once with a RunFolderError naming the task, never a silent fresh start.
defaults:
  - train
  - override /experiment: finetune
  - _self_

task_name: main_table_finetune_C${model.base_channel}
stage: finetune
init_from: latest:main_table_pretrain_C${model.base_channel}:seed=${seed}   # the pretrain run of this C and seed
group: main_table
run_name: main_table-${stage}-C${model.base_channel}
tags: [main_table, "${variant}", "C=${model.base_channel}", "${stage}"]

data:
  train_sets: [omnihouse, sunny]
  test_sets: [omnithings, omnihouse, sunny, cloudy, sunset]

hydra:
  sweeper:
    params:
      model.base_channel: 4,8,32,64
