# Every fast path against the plain float32 path on the device you have:
#   python -m icg_lightning.fast_check device=cuda models=[gwcnet_gc,igev_stereo]
# (src/icg_lightning/fast_check.py says what is compared). One record goes to fast_check.json
# in the run folder and, as a Markdown block naming the machine, is appended to results_md.
defaults:
  - _self_
  - teacher: aliked_lightglue
  - icg: full
  - paths: default
  - hydra: default
task_name: fast_check
models: [gwcnet_cpu, igev_cpu] # options of conf/model/
device: cpu # cpu | cuda
threads: null # torch.set_num_threads; null keeps the default
batch: 2 # Motorcycle crops (1-4)
size: [128, 256] # [H, W] of each crop (multiples of 32 for IGEV)
seed: 0 # the networks' initialisation, unless checkpoint is set
checkpoint: null # a training checkpoint: its network's weights are checked instead
paths_to_check: [bf16-mixed, channels_last, compile]
compile_backend: inductor # torch.compile backend (aot_eager compiles in seconds on a CPU)
flush_denormals: true
keep_freed_memory: true
results_md: ${paths.root_dir}/experiments/results/fast_check.md # null: only fast_check.json
