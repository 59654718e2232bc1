# @package _global_
# Paper Tables 2 and 5 (IGEV-Stereo rows): fine-tune a SceneFlow IGEV on KITTI 2012 + 2015.
#   python -m icg_lightning.train +experiment=kitti_igev init_from=PATH.ckpt data.root=/path/to/kitti
defaults:
  - override /data: kitti_mix_igev
  - override /model: igev_stereo
  - override /teacher: superpoint_superglue
  - override /icg: full
  - override /optim: igev
  - override /trainer: gpu

task_name: kitti_igev
tags: [kitti, igev, icg]
test_benchmarks: []
trainer:
  max_epochs: 1000
  check_val_every_n_epoch: 50
