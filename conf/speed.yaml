# Speed benchmark: python -m icg_lightning.bench [model=gwcnet_g height=256 width=512 ...]
# Times, on random input of the given size: the bare network's inference forward, one
# training step of the baseline (icg=none, no teacher) and one with the chosen icg + teacher
# (their ratio is the ICG training overhead), and the teacher alone. For peak memory, run it
# under /usr/bin/time -v. Results go to speed.json in the run folder.
defaults:
  - _self_
  - model: gwcnet_cpu
  - teacher: aliked_lightglue
  - icg: full
  - optim: cpu_default
  - paths: default
  - hydra: default
task_name: speed
device: cpu
threads: null # torch.set_num_threads; null keeps the default
batch_size: 2
height: 128
width: 256
warmup: 1
repeats: 3
precision: fp32 # fp32 | bf16 (autocast; on GPUs)
stages: [inference, train_baseline, train_icg, teacher]
flush_denormals: true # false shows what denormal floats cost on the CPU (see utils.flush_denormals)
