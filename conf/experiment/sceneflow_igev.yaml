# @package _global_
# IGEV-Stereo on SceneFlow with the full ICG method (paper Tables 1 and 4: EPE 0.479 -> 0.447).
#   python -m icg_lightning.train +experiment=sceneflow_igev data.root=/path/to/sceneflow
# Recipe: 80 epochs (the paper; the official IGEV counts 200k steps at batch 8), AdamW 2e-4,
# one-cycle, grad clip 1.0, frozen BN, bf16; crops 320x736 with IGEV's augmentation.
defaults:
  - override /data: sceneflow_igev
  - override /model: igev_stereo
  - override /teacher: superpoint_superglue
  - override /icg: full
  - override /optim: igev
  - override /trainer: gpu

task_name: sceneflow_igev
tags: [sceneflow, igev, icg]
test_benchmarks: []
trainer:
  max_epochs: 80
module:
  image_log_every_n_steps: 1000
