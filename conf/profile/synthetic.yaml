# @package _global_
# One switch from the paper's real data to CPU-sized runs on the synthetic presets (omnithings, omnihouse, sunny,
# cloudy, sunset; rendered once into ${paths.cache_dir}/synthetic and reused): `profile=synthetic`.
# The preset names are the real datasets' names, so a sweep's data.train_sets / data.test_sets carry over; the
# schedule is set per stage in steps. Sized for the ablation sweep (5 variants x 3 seeds) on 2 CPU cores within
# 90 minutes (its measured time and results: sweeps/README.md, "How long" and "What the synthetic ablation
# found"). The measurements behind each choice: BENCHMARKS.md, "Synthetic ablation budget".
defaults:
  - override /data: synthetic_main   # 1/8 of the urban rig: 96x100 fisheyes -> 32x128 panorama, N = 32
  - override /trainer: cpu
  - override /logger: wandb          # CSV + wandb offline files in every run folder
  # A sweep's jobs side by side, one per CPU: at this size a second thread speeds a step up little, so two
  # one-thread jobs do about twice the work of one two-thread job.
  - override /hydra/launcher: cpu_parallel
profile:
  name: synthetic
  # Training steps and train sets per stage (a run without a stage takes the pretrain values). A sweep's own
  # data.train_sets wins over these (the sweep file is merged last). 1600 pretrain steps: the ablation's 15 jobs
  # then fit in 90 minutes on 2 cores, and on the epoch checkpoints of 2000-step runs every variant's mean test
  # error at ~1600 steps is within 0.05x the constant predictor's of its error at 2000.
  steps:
    pretrain: 1600
    finetune: 500
  # The one-cycle's warm-up fraction per stage (of schedule_steps: 350 steps when pretraining). With the paper's 1 %
  # (70 steps to the peak) some seeds saturate the ConvGRU's gates within those steps (pre-activations ~100, no
  # gradient reaches the GRU or anything before it) and stay at the constant predictor for the whole run; with
  # 350 steps the same seeds start to match. A fine-tune starts from a trained network and keeps the paper's.
  pct_start:
    pretrain: 0.05
    finetune: 0.01
  train_sets:
    pretrain: [omnithings]
    finetune: [omnihouse, sunny]
data:
  train_sets: ${oc.select:profile.train_sets.${oc.select:stage,pretrain},${profile.train_sets.pretrain}}
  test_sets: [omnithings, omnihouse, sunny, cloudy, sunset]
  num_workers: 0               # one process per job: loading a 1/8-size frame is a few % of a step
  # Each preset swept with its own grids, as sweeps/README.md's synthetic tables ran (the paper experiments sweep
  # with the first set's; a synthetic fine-tune records the deviation `grids`).
  shared_grids: null
# CPU runs: fp32 (the paper experiments' fp16-mixed is CUDA only; recorded as the deviation `precision`).
precision: fp32
model:
  iters: 6                     # train and test: at 12 iterations half the steps fit (recorded as a deviation)
  # Keep every activation: at 1/8 size a step holds a few hundred MB either way, and recomputing the extractor in
  # the backward pass costs time for memory nothing needs here. The same gradients, bit for bit.
  recompute: none
  # The extractor's last kernel starts at zero mean per output channel (recorded as the deviation
  # `initialisation`). With PyTorch's default draw the features start with an offset common to every channel, every
  # correlation starts positive, and all_weighting, whose two volumes start as nearly the same mix, learns least
  # (measured at 1600 steps: BENCHMARKS.md, "Synthetic ablation budget").
  encoder_centred_init: true
module:
  # A high, nearly constant rate: the one-cycle is laid out over 7000 steps, so it is still near its peak when the
  # run stops; annealed over the run's own length the same steps learn far less.
  lr: 1.4e-3
  schedule_steps: 7000
  pct_start: ${oc.select:profile.pct_start.${oc.select:stage,pretrain},${profile.pct_start.pretrain}}
trainer:
  max_epochs: -1
  max_steps: ${oc.select:profile.steps.${oc.select:stage,pretrain},${profile.steps.pretrain}}
  max_time: null
  val_check_interval: null
  check_val_every_n_epoch: 5
