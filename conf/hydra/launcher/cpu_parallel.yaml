# A CPU sweep's jobs side by side, one per CPU this process may use (Hydra's joblib launcher, a core dependency;
# joblib gives each job's torch CPUs // jobs threads). Select with `-m hydra/launcher=cpu_parallel`; the synthetic
# profile does. A second thread speeds up the step of a small CPU-sized run little, so two one-thread jobs on two
# cores train about twice the steps of one two-thread job (BENCHMARKS.md).
defaults:
  - joblib

n_jobs: ${romni_cpus:}
