# Export the bare network from a training checkpoint:
#   python -m icg_lightning.export ckpt_path=PATH [output=net.pt]
# The ICG heads are dropped; the file loads with strict=True into the baseline built from
# its `model_config` (icg_lightning.checkpoints.build_network).
defaults:
  - _self_
  - paths: default
  - hydra: default
task_name: export
ckpt_path: ???
output: ${paths.output_dir}/net.pt
