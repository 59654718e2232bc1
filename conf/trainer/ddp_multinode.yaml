# Several nodes; under SLURM (hydra/launcher=slurm) Lightning reads the node layout from the
# environment. devices = GPUs per node.
defaults:
  - ddp
num_nodes: 2
devices: 4
