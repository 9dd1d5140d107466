_target_: lightning.pytorch.Trainer
default_root_dir: ${paths.run_dir}
max_epochs: 30
# None: run as many steps as the epochs allow. Set for a time- or step-boxed run.
max_steps: -1
max_time: null
accelerator: cpu
devices: 1
precision: 32-true   # set by the top-level precision key (conf/train.yaml)
gradient_clip_val: 1.0   # the official clip_grad_norm_(1.0)
check_val_every_n_epoch: 1
val_check_interval: null
log_every_n_steps: 10
limit_train_batches: null
limit_val_batches: null
limit_test_batches: null
num_sanity_val_steps: 0
deterministic: false
enable_model_summary: true
