# Where a run writes: one folder per run, and per job of a sweep, under logs/<task_name>/.
# Hydra keeps the composed config and the overrides in each folder's .hydra/.
run:
  dir: ${paths.log_dir}/${task_name}/runs/${now:%Y-%m-%d}_${now:%H-%M-%S}
sweep: # -m: the sweep's folder; each job gets a numbered subfolder (Hydra's default subdir)
  dir: ${paths.log_dir}/${task_name}/multiruns/${now:%Y-%m-%d}_${now:%H-%M-%S}

# Hydra's console and file logging as it ships, but the log file is named after the task
# (train.log, eval.log, ...) rather than after the Python module.
job_logging:
  handlers:
    file:
      filename: ${hydra.runtime.output_dir}/${task_name}.log
