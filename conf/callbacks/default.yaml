# Best checkpoint by validation EPE, written only after a validation; last.ckpt every N steps
# and at the end of training, whatever the metric does (resume with ckpt_path=last); LR monitor.
model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "epoch_{epoch:03d}"
  monitor: ${optimized_metric}
  mode: min
  save_last: false # last.ckpt is last_checkpoint's: step-based, independent of the metric
  save_top_k: 1
  save_on_train_epoch_end: false # only at validation end: the best is always a validated state
  auto_insert_metric_name: false
last_checkpoint:
  _target_: icg_lightning.callbacks.LastCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  every_n_train_steps: 100 # about 4 min of the embedded default on 2 CPU cores
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
