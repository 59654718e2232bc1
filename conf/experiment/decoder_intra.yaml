# @package _global_
# Paper Table 7, intra-view decoder depth (GwcNet, L_intra only):
#   python -m icg_lightning.train -m +experiment=decoder_intra icg.intra_layers=1,2,4
defaults:
  - sceneflow_gwcnet
  - override /icg: intra

task_name: decoder_intra
tags: [sceneflow, gwcnet, decoder, intra]
