# Where data, logs and outputs live. ICG_ROOT moves everything (default: the current folder).
root_dir: ${oc.env:ICG_ROOT,.}
data_dir: ${paths.root_dir}/data
log_dir: ${paths.root_dir}/logs
output_dir: ${hydra:runtime.output_dir}
work_dir: ${hydra:runtime.cwd}
