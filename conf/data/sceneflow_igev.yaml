# SceneFlow with IGEV-Stereo's training recipe (the data option of +experiment=sceneflow_igev).
# Same layout and test protocol as sceneflow.yaml; training augmentation is IGEV's dense augmentor
# (crop 320x736, scale/stretch, colour jitter, right-image eraser, y jitter) and batch 8.
# Real SceneFlow (FlyingThings3D + Monkaa + Driving finalpass, 35,454 train / 4,370 test pairs)
# as the archives unpack: root/{FlyingThings3D,Monkaa,Driving}/{frames_finalpass,disparity}/...
# Evaluation counts pixels with 0 < gt < 192 (max_disp_valid).
_target_: icg_lightning.data.datamodule.StereoDataModule
root: ${paths.data_dir}/sceneflow
prepare: null

train_dataset:
  _target_: icg_lightning.data.sceneflow.SceneFlowDataset
  _partial_: true
  split: train
  subsets: [FlyingThings3D, Monkaa, Driving]
  render_pass: finalpass
  max_disp_valid: 192
  transform:
    _target_: icg_lightning.data.augment.IGEVAugment
    crop_size: [320, 736]

val_dataset:
  _target_: icg_lightning.data.sceneflow.SceneFlowDataset
  _partial_: true
  split: test
  subsets: [FlyingThings3D]
  render_pass: finalpass
  max_disp_valid: 192

test_dataset: ${.val_dataset}

batch_size: 8
eval_batch_size: 1
num_workers: 2
pin_memory: true
