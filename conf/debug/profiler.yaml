# @package _global_
# Lightning's simple profiler over a short run; the report goes to the run folder.
trainer:
  max_epochs: 1
  limit_train_batches: 20
  limit_val_batches: 2
  profiler:
    _target_: lightning.pytorch.profilers.SimpleProfiler
    dirpath: ${paths.output_dir}
    filename: profile
