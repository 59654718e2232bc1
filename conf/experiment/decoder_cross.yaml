# @package _global_
# Paper Table 7, cross-view decoder depth (GwcNet, full method):
#   python -m icg_lightning.train -m +experiment=decoder_cross icg.cross_layers=0,4,6
# With 0 layers the assignment is cosine similarity + softmax (paper sec. 4.4).
defaults:
  - sceneflow_gwcnet

task_name: decoder_cross
tags: [sceneflow, gwcnet, decoder, cross]
