# Data parallel over processes on the CPU (gloo): for testing DDP code paths without GPUs.
defaults:
  - default
accelerator: cpu
devices: 2
strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  process_group_backend: gloo
  find_unused_parameters: false
  start_method: popen
use_distributed_sampler: false  # the DataModule shards (no padded eval batches)
