# Hydra settings of romni-eval / romni-predict. Hydra's own files (.hydra/, <app>.log) go to a folder of their own
# under ${paths.runs_dir}/<task_name>/, never into the source tree, the working directory or output_dir.
# (Unlike hydra/default.yaml this needs no ${resume}: the inference apps never resume.)
run:
  dir: ${paths.runs_dir}/${task_name}/${now:%Y-%m-%d_%H-%M-%S}_${romni_uid:}
sweep:
  dir: ${paths.runs_dir}/${task_name}/multirun/${now:%Y-%m-%d_%H-%M-%S}
  subdir: ${hydra.job.num}
output_subdir: .hydra
job:
  chdir: false
job_logging:
  handlers:
    file:
      filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
