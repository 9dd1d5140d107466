# One folder per run; a resumed run (resume=...) continues in its own folder and keeps the first config.
run:
  dir: ${romni_run_dir:${resume},${paths.runs_dir}/${task_name}/${now:%Y-%m-%d_%H-%M-%S}_${romni_uid:}}
sweep:
  dir: ${paths.runs_dir}/${task_name}/multirun/${now:%Y-%m-%d_%H-%M-%S}
  # A job that resumes a run (romni-study resume) continues in that run's own folder.
  subdir: ${romni_sweep_subdir:${resume},${hydra.job.num}}
output_subdir: ${romni_hydra_subdir:${resume}}
job:
  chdir: false
job_logging:
  handlers:
    file:
      filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
# A multirun holds <sweep dir>/launch.lock while its jobs run: romni-study tells its jobs not started yet (pending)
# from cells nobody launched (missing).
callbacks:
  launch_lock:
    _target_: romnistereo.apps.launch_lock.LaunchLock
