# @package _global_
# A few batches of each split for quick checks.
trainer:
  max_epochs: 2
  limit_train_batches: 4
  limit_val_batches: 2
  limit_test_batches: 2
data:
  num_workers: 0
