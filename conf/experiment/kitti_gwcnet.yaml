# @package _global_
# Paper Table 5 / Table 2 (GwcNet rows): fine-tune a SceneFlow model on KITTI 2012 + 2015.
#   python -m icg_lightning.train +experiment=kitti_gwcnet \
#       init_from=logs/sceneflow_gwcnet/runs/.../checkpoints/last.ckpt data.root=/path/to/kitti
# 1000 epochs, Adam 1e-3 halved after epochs 200/400/600/700/800. The paper uses GwcNet-g for
# its KITTI 2015 model and GwcNet-gc otherwise: model=gwcnet_g data=kitti15 for that row.
defaults:
  - override /data: kitti_mix
  - override /model: gwcnet_gc
  - override /teacher: superpoint_superglue
  - override /icg: full
  - override /optim: gwcnet_kitti
  - override /trainer: gpu

task_name: kitti_gwcnet
tags: [kitti, gwcnet, icg]
test_benchmarks: []
trainer:
  max_epochs: 1000
  check_val_every_n_epoch: 50
