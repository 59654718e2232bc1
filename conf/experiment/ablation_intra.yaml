# @package _global_
# Paper Table 4 (ablation of the components, GwcNet on SceneFlow), row: icg=intra.
#   python -m icg_lightning.train +experiment=ablation_intra data.root=/path/to/sceneflow
# All four rows as one sweep:
#   python -m icg_lightning.train -m +experiment=ablation_full icg=none,intra,intra_soft,full
# The IGEV-Stereo half needs IGEV's data recipe too (data=sceneflow_igev: IGEVAugment 320x736,
# batch 8), so it is a sweep of its own experiment, not model=igev_stereo on this one:
#   python -m icg_lightning.train -m +experiment=sceneflow_igev icg=none,intra,intra_soft,full
defaults:
  - sceneflow_gwcnet
  - override /icg: intra

task_name: ablation_intra
tags: [sceneflow, gwcnet, ablation, intra]
