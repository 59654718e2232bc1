# SceneFlow with IGEV-Stereo's training recipe (the data option of +experiment=sceneflow_igev):
# sceneflow.yaml's layout and test protocol, with IGEV's dense augmentor (crop 320x736,
# scale/stretch, colour jitter, right-image eraser, y jitter) and batch 8.
defaults:
  - sceneflow
  - override transform@train_dataset.transform: igev_dense
  - _self_

batch_size: 8
