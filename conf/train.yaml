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
# Resume a killed run: its run folder (its newest checkpoint, by step) or a checkpoint path. The run continues in
# that same folder.
resume: null
# Start from another run's weights (fine-tuning): a checkpoint (.ckpt ours, .pth official) or a run folder.
# Weights only: optimizer and schedule start fresh. The parent is recorded as the run's lineage.
init_from: null
# The one precision key: fp32 | bf16 | fp16-mixed (the official training: CUDA fp16 autocast with a gradient
# scaler). It sets trainer.precision (32-true | bf16-mixed | 16-mixed) and the model's autocast; README, "Precision".
precision: fp32
# Refresh checkpoints/last.ckpt every this many training steps (and at every epoch end; 0: epoch ends only).
# 500 steps of the paper's recipe take a few minutes on one GPU, so a crash loses less than ~10 minutes.
checkpoint_every_n_steps: 500
# In a SLURM batch task (SLURM_NTASKS set): on requeue_signal (sbatch --signal=USR1@<seconds>) the run saves
# checkpoints/requeue.ckpt at a batch end in its folder (named slurm_<job id>) and requeues the job, which then
# resumes there.
cluster:
  auto_requeue: true
  requeue_signal: SIGUSR1
# Test the final weights on data.test_sets after fitting.
test: true
# What romni-train returns to Hydra's sweeper, for an optimising sweeper to minimise (sweeps/lr_search.yaml): a metric
# the run logged, e.g. val/MAE (the mean validation MAE at the last validation); null returns nothing. A named
# metric the run did not log is an error.
objective: null
# Refuse a run folder that already holds results (only reachable by naming hydra.run.dir by hand).
overwrite: false
# Free-form tags and grouping for the loggers (sweeps set these).
tags: []
group: null
stage: null
