# Data parallel over processes on the CPU (gloo): for testing DDP code paths without GPUs.
defaults:
  - default
accelerator: cpu
devices: 2
strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  process_group_backend: gloo
  find_unused_parameters: false
  # A rank that dies without a clean exit makes the others fail after this long instead of 30 minutes.
  timeout:
    _target_: datetime.timedelta
    minutes: 10
  start_method: popen
use_distributed_sampler: false  # the DataModule shards (no padded eval batches)
