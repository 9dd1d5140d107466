# SLURM through Hydra's submitit launcher (pip install -e '.[slurm]'); select with `-m hydra/launcher=slurm`.
# One SLURM task per DDP process: Lightning's SLURM environment refuses trainer.devices that do not match the
# job's tasks per node. Every key is overridable, e.g. hydra.launcher.partition=gpu hydra.launcher.timeout_min=240.
defaults:
  - submitit_slurm

# The plugin's launcher with a wait that follows SLURM's job states (src/romnistereo/apps/slurm_launcher.py): a job
# that requeued itself is still running (one line per requeue); a job cancelled (scancel) or ended without a result
# is named in one line, and the command exits 1 once the other jobs have finished. No sacct needed.
_target_: hydra_plugins.romnistereo_slurm.launcher.RomniSlurmLauncher

# trainer.devices must be the node's GPU count: -1 or "auto" cannot size a SLURM allocation (refused, naming the key).
# Resolved once per submission from the command line: a sweep over trainer.devices needs one submission per value.
tasks_per_node: ${romni_slurm_tasks:${trainer.devices}}
nodes: ${oc.select:trainer.num_nodes,1}
# One GPU per task; a CPU-only job sets hydra.launcher.gpus_per_node=null.
gpus_per_node: ${.tasks_per_node}
# Loader workers follow this (SLURM_CPUS_PER_TASK).
cpus_per_task: 8
mem_gb: 64             # per node
timeout_min: 1440      # the job's time limit
# On SIGUSR1, which SLURM sends this many seconds before the time limit, the run saves checkpoints/requeue.ckpt at
# the end of the batch in progress and requeues the job (cluster.* in conf/train.yaml; submitit's own signal, USR2,
# is replaced: nothing listens to it).
signal_delay_s: 300
additional_parameters:
  signal: USR1@${hydra.launcher.signal_delay_s}
  requeue: true        # let `scontrol requeue` put the job back in the queue
# The run requeues the job itself (submitit's own requeue answers USR2, which SLURM no longer sends).
max_num_timeout: 0
