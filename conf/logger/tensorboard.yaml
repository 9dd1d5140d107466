# TensorBoard event files (plus CSV) under <run_dir>/tensorboard; needs the extra: pip install -e '.[tensorboard]'.
# View with `tensorboard --logdir <run_dir>/tensorboard`.
tensorboard:
  _target_: lightning.pytorch.loggers.TensorBoardLogger
  save_dir: ${paths.run_dir}
  name: tensorboard
  version: ${romni_log_version:${resume}}
csv:
  _target_: lightning.pytorch.loggers.CSVLogger
  save_dir: ${paths.run_dir}
  name: csv
  version: ${romni_log_version:${resume}}
