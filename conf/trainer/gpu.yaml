# One GPU, bf16 mixed precision.
defaults:
  - default
accelerator: gpu
devices: 1
precision: bf16-mixed
benchmark: true
