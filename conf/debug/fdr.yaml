# @package _global_
# One training + one validation + one test batch, no logger, no checkpoint: a smoke test.
defaults:
  - override /logger: csv
trainer:
  fast_dev_run: true
  accelerator: cpu
  devices: 1
data:
  num_workers: 0
test_benchmarks: []
