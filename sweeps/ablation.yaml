# Paper Table III (ablation): the five variants at C = 4, trained on OmniThings for 30 epochs (the pretrain recipe),
# tested on OmniThings, OmniHouse and Sunny. Fifteen jobs: the five variants (conf/variant/) x seeds 0, 1, 2, for the
# report's means, standard deviations and intervals (seed=0 alone: five jobs).
#   romni-train -m --config-dir sweeps --config-name ablation                      # real data (paths.data_root)
#   romni-train -m --config-dir sweeps --config-name ablation profile=synthetic    # CPU-sized, synthetic presets
# Runs: ${paths.runs_dir}/ablation/multirun/<time>/<job>/; report: romni-report <that folder> --out <dir>.
defaults:
  - train                          # conf/train.yaml (the app's config path); this file is merged on top
  - override /experiment: pretrain
  - _self_

task_name: ablation
stage: pretrain
# Grouping for wandb (group, tags; job_type = stage) and for romni-report (variant, C, stage from the config).
group: ablation
run_name: ablation-${variant}-C${model.base_channel}
tags: [ablation, "${variant}", "C=${model.base_channel}", "${stage}"]

model:
  base_channel: 4
data:
  train_sets: [omnithings]
  test_sets: [omnithings, omnihouse, sunny]

hydra:
  sweeper:
    params:
      variant: interleaving,all_weighting,no_grid_embedding,zero_context,full
      seed: 0,1,2
