# romni-train: fit, then test on every configured test set. Each run gets its own folder (paths.run_dir).
defaults:
  - _self_
  - paths: default
  - hydra: default
  - model: romnistereo
  - data: synthetic
  - module: default
  - trainer: cpu
  - logger: wandb
  - callbacks: default
  - variant: full          # ablation row of Table III (conf/variant/); saved as the key `variant`
  - experiment: main       # the main job (conf/experiment/main.yaml); experiment=pretrain|finetune|... replaces it
  - profile: real          # real | synthetic: one switch to CPU-sized synthetic data (conf/profile/)

task_name: train
seed: 0
# Resume a killed run: its run folder or a checkpoint path. The run continues in that same folder.
resume: null
# Start from another run's weights (fine-tuning): a checkpoint (.ckpt ours, .pth official) or a run folder.
# Weights only: optimizer and schedule start fresh. The parent is recorded as the run's lineage.
init_from: null
# Test the final weights on data.test_sets after fitting.
test: true
# Refuse a run folder that already holds results (only reachable by naming hydra.run.dir by hand).
overwrite: false
# Free-form tags and grouping for the loggers (sweeps set these).
tags: []
group: null
stage: null
