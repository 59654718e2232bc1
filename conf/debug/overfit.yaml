# @package _global_
# Overfit a single batch: a method that cannot do this has a bug.
trainer:
  max_epochs: 200
  overfit_batches: 1
  check_val_every_n_epoch: 50
test_benchmarks: []
