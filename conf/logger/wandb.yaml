# Weights & Biases, offline by default (WANDB_MODE unset -> offline): files under the run folder,
# upload later with `wandb sync <run_dir>/wandb/offline-run-*`. No account or network needed.
wandb:
  _target_: lightning.pytorch.loggers.WandbLogger
  project: romnistereo
  save_dir: ${paths.run_dir}
  offline: ${romni_wandb_offline:}
  name: ${oc.select:run_name,null}
  group: ${group}
  tags: ${tags}
  job_type: ${stage}            # pretrain | finetune (null for a run without a stage)
  log_model: false
csv:
  _target_: lightning.pytorch.loggers.CSVLogger
  save_dir: ${paths.run_dir}
  name: csv
  version: ${romni_log_version:${resume}}
