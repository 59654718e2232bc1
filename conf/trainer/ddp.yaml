# Several GPUs on one node with DistributedDataParallel. data.batch_size is per GPU: the
# paper's GwcNet recipe (8 pairs per step) is 4 GPUs x 2 or 2 x 4.
defaults:
  - default
accelerator: gpu
devices: 4
strategy: ddp
sync_batchnorm: true
precision: bf16-mixed
use_distributed_sampler: true
