# IGEV-Stereo's recipe (official train_stereo.py): AdamW lr 2e-4, wd 1e-5, eps 1e-8; one-cycle
# with a 1% linear warm-up then linear decay, stepped every optimizer step; grad-norm clip 1.0.
# Mixed precision: use trainer.precision=bf16-mixed (fp16 overflows in the GRU/volume path;
# the model keeps the geometry lookup in float32 itself).
lr: 2.0e-4 # the one learning rate: the optimizer's, and the one-cycle peak where there is one
optimizer:
  _target_: torch.optim.AdamW
  _partial_: true
  lr: ${optim.lr}
  weight_decay: 1.0e-5
  eps: 1.0e-8
scheduler:
  _target_: torch.optim.lr_scheduler.OneCycleLR
  _partial_: true
  # total_steps is not set here: the LightningModule fills it in from the trainer
  # (trainer.estimated_stepping_batches); the official run uses num_steps + 100.
  max_lr: ${optim.lr}
  pct_start: 0.01
  cycle_momentum: false
  anneal_strategy: linear
interval: step
gradient_clip_val: 1.0
