# SLURM through Hydra's submitit launcher (pip install hydra-submitit-launcher, in the dev
# extras). One SLURM task per GPU: Lightning reads SLURM's environment and sets up DDP itself.
#   python -m icg_lightning.train -m hydra/launcher=slurm trainer=ddp data.batch_size=4 \
#       +experiment=sceneflow_gwcnet                  # 4 GPUs x 4 = GwcNet's 16 pairs a step
#   python -m icg_lightning.train -m hydra/launcher=slurm trainer=ddp_multinode \
#       trainer.num_nodes=2 data.batch_size=1 +experiment=sceneflow_igev \
#       model.backbone_weights=/path/to/mobilenetv2_100.pth   # 2 x 4 x 1 = IGEV's 8 pairs a step
#   (sceneflow_igev requires its ImageNet backbone: without it the job stops at once)
# data.batch_size is per GPU (train warns when the total differs from recipe_batch_size). The
# node count is trainer.num_nodes, which the launcher's nodes follows: setting
# hydra.launcher.nodes to another value makes SLURM and Lightning disagree.
# Each job of a sweep is one SLURM array task.
defaults:
  - submitit_slurm

timeout_min: 4320
# A job that reaches timeout_min is requeued up to this many times (a preempted one always is):
# submitit signals it signal_delay_s before the end and requeues it with the same command line
# and run folder, and train resumes from that folder's checkpoints/last.ckpt, as SLURM's
# SLURM_RESTART_COUNT says it was requeued (train.checkpoint_to_resume). It loses the steps
# since that last.ckpt (callbacks.last_checkpoint.every_n_train_steps).
max_num_timeout: 3
nodes: ${oc.select:trainer.num_nodes,1}
gpus_per_node: ${trainer.devices}
tasks_per_node: ${trainer.devices}
cpus_per_task: 8
mem_gb: 64
partition: null
account: null
array_parallelism: 8
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
