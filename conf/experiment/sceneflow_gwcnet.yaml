# @package _global_
# GwcNet-gc on SceneFlow with the full ICG method (paper Table 4, last GwcNet row; Table 1's
# "Ours" is IGEV-Stereo's: sceneflow_igev, with GwcNet there only as the baseline 0.765).
#   python -m icg_lightning.train +experiment=sceneflow_gwcnet data.root=/path/to/sceneflow
# Recipe (paper sec. 4.1): 64 epochs, Adam 1e-3 halved after epochs 20/32/40/48/56, batch 16
# (GwcNet main.py default; data.batch_size is per GPU with trainer=ddp), random 256x512 crops; the paper's
# teacher is SuperPoint + SuperGlue (teacher.superpoint_weights=... teacher.superglue_weights=...).
defaults:
  - override /data: sceneflow
  - override /model: gwcnet_gc
  - override /teacher: superpoint_superglue
  - override /icg: full
  - override /optim: gwcnet
  - override /trainer: gpu

task_name: sceneflow_gwcnet
tags: [sceneflow, gwcnet, icg]
test_benchmarks: []
trainer:
  # GwcNet trains in float32 (its main.py has no autocast); trainer=gpu's bf16-mixed is
  # IGEV-Stereo's kind of recipe (its train_stereo.py runs under autocast)
  precision: 32-true
  max_epochs: 64
module:
  image_log_every_n_steps: 1000
