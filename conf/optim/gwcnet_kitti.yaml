# GwcNet fine-tuning on KITTI (paper, sec. 4.1): Adam lr 1e-3, 1000 epochs, lr halved after
# epochs 200, 400, 600, 700 and 800. Use with trainer.max_epochs=1000.
defaults:
  - gwcnet
scheduler:
  milestones: [200, 400, 600, 700, 800]
