# Lightning Trainer. Choose hardware with trainer=cpu|gpu|ddp|ddp_multinode.
_target_: lightning.pytorch.Trainer
default_root_dir: ${paths.output_dir}
accelerator: auto
devices: 1
precision: 32-true # bf16-mixed on GPUs (fp16 overflows in IGEV's GRUs)
max_epochs: 4 # the embedded default: 4 epochs of the 400 synthetic pairs (~15 min on 2 cores)
min_epochs: 1
gradient_clip_val: ${oc.select:optim.gradient_clip_val,null}
check_val_every_n_epoch: 1
log_every_n_steps: 20
num_sanity_val_steps: 0
deterministic: false
benchmark: false
max_steps: -1
limit_train_batches: null # null = all; an int = that many batches, a float = that fraction
limit_val_batches: null
limit_test_batches: null
