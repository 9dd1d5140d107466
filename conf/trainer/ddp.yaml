# Multi-GPU / multi-node data parallel. Multi-node: set num_nodes and launch one process per node
# (torchrun, SLURM srun, or the submitit launcher: hydra/launcher=slurm, see README).
defaults:
  - default
accelerator: gpu
devices: -1
num_nodes: 1
strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  process_group_backend: nccl
  find_unused_parameters: false
  # A rank that dies without a clean exit makes the others fail after this long instead of 30 minutes.
  timeout:
    _target_: datetime.timedelta
    minutes: 10
sync_batchnorm: true
use_distributed_sampler: false  # the DataModule shards (no padded eval batches)
