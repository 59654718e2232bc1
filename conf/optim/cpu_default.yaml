# The embedded default's short CPU schedule: Adam lr 1e-3, one-cycle over the whole run
# (total_steps is filled in from the trainer), so a run of a few thousand steps still ends at
# a low learning rate. Not a paper recipe: see optim/gwcnet.yaml and optim/igev.yaml for those.
lr: 1.0e-3 # the one learning rate: the optimizer's, and the one-cycle peak where there is one
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: ${optim.lr}
  betas: [0.9, 0.999]
  # One fused kernel over all parameters instead of a loop of small ops per tensor: the Adam
  # step of the default ICG run (288 tensors, 2.48 M parameters) takes 2.5 ms instead of
  # 12.3 ms on 2 CPU threads, with parameters equal within 1.5e-8 after 24 steps. CPU fused
  # Adam needs torch >= 2.4 (the project pins 2.13).
  fused: true
scheduler:
  _target_: torch.optim.lr_scheduler.OneCycleLR
  _partial_: true
  max_lr: ${optim.lr}
  pct_start: 0.05
  anneal_strategy: cos
  cycle_momentum: false
interval: step
gradient_clip_val: null
