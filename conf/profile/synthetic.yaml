# @package _global_
# One switch from the paper's real data to a CPU-sized run on the synthetic presets (omnithings, omnihouse, sunny,
# cloudy, sunset; rendered once into ${paths.cache_dir}/synthetic and reused): `profile=synthetic`.
# The preset names are the real datasets' names, so a sweep's data.train_sets / data.test_sets carry over; the
# schedule shrinks per stage. Sized so that the 5-variant ablation sweep ends on 2 CPU cores within an hour.
defaults:
  - override /data: synthetic
  - override /trainer: cpu
  - override /logger: wandb      # CSV + wandb offline files in every run folder
profile:
  name: synthetic
  # Epochs and train sets per stage (a run without a stage takes the pretrain values). A sweep's own
  # data.train_sets wins over these (the sweep file is merged last).
  epochs:
    pretrain: 2
    finetune: 1
  train_sets:
    pretrain: [omnithings]
    finetune: [omnihouse, sunny]
data:
  train_sets: ${oc.select:profile.train_sets.${oc.select:stage,pretrain},${profile.train_sets.pretrain}}
  test_sets: [omnithings, omnihouse, sunny, cloudy, sunset]
  frames: 32                   # per preset: 25 train (3 of them validation), 7 test
  max_val_frames: 4
  max_test_frames: 8
trainer:
  max_epochs: ${oc.select:profile.epochs.${oc.select:stage,pretrain},${profile.epochs.pretrain}}
