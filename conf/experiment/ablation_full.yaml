# @package _global_
# Paper Table 4 (ablation of the components, GwcNet on SceneFlow), row: icg=full.
#   python -m icg_lightning.train +experiment=ablation_full data.root=/path/to/sceneflow
# All four rows as one sweep:
#   python -m icg_lightning.train -m +experiment=ablation_full icg=none,intra,intra_soft,full
# With model=igev_stereo optim=igev trainer.max_epochs=80 the same rows give the IGEV-Stereo half.
defaults:
  - sceneflow_gwcnet
  - override /icg: full

task_name: ablation_full
tags: [sceneflow, gwcnet, ablation, full]
