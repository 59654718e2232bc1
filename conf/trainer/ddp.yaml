# Several GPUs on one node with DistributedDataParallel. data.batch_size is per GPU: GwcNet's
# recipe (16 pairs per step, its main.py default) is 4 GPUs x 4.
defaults:
  - default
accelerator: gpu
devices: 4
strategy: ddp
sync_batchnorm: true
precision: bf16-mixed
use_distributed_sampler: true
