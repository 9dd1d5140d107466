# Checkpoints every epoch plus a crash-safe last.ckpt every checkpoint_every_n_steps; LR monitor; Rich progress; visualisation.
model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.run_dir}/checkpoints
  filename: "epoch{epoch:03d}"
  auto_insert_metric_name: false
  save_top_k: -1
  every_n_epochs: 1
  save_last: true
  save_on_train_epoch_end: true
  enable_version_counter: false   # both callbacks refresh the one last.ckpt (never last-v1.ckpt)
# last.ckpt refreshed every checkpoint_every_n_steps training steps (conf/train.yaml), written atomically.
last_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.run_dir}/checkpoints
  filename: "step{step:08d}"
  auto_insert_metric_name: false
  save_top_k: 0
  every_n_train_steps: ${checkpoint_every_n_steps}
  save_last: true
  enable_version_counter: false
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
progress_bar:
  _target_: lightning.pytorch.callbacks.RichProgressBar
  leave: true
visualization:
  _target_: romnistereo.training.callbacks.VisualizationCallback
  every_n_epochs: 1
  max_images: 1
