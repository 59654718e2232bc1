# GwcNet on SceneFlow (paper, sec. 4.1): Adam lr 1e-3, 64 epochs, lr halved after epochs
# 20, 32, 40, 48 and 56. Use with trainer.max_epochs=64.
lr: 1.0e-3 # the one learning rate: the optimizer's, and the one-cycle peak where there is one
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: ${optim.lr}
  betas: [0.9, 0.999]
scheduler:
  _target_: torch.optim.lr_scheduler.MultiStepLR
  _partial_: true
  milestones: [20, 32, 40, 48, 56]
  gamma: 0.5
interval: epoch
gradient_clip_val: null
