# Predict the disparity of image pairs with the bare network:
#   python -m icg_lightning.predict ckpt_path=PATH left=im0.png right=im1.png
# or a whole test split: python -m icg_lightning.predict ckpt_path=PATH data=kitti15 [kitti_format=true]
# Writes <id>.pfm (float disparity), <id>.png (colour) and, with kitti_format, the KITTI
# submission PNG (uint16, round(d*256), original size) into output_dir.
defaults:
  - _self_
  - data: null
  - model: null
  - trainer: default
  - paths: default
  - hydra: default
task_name: predict
ckpt_path: ???
left: null
right: null
output_dir: ${paths.output_dir}/predictions
kitti_format: false
eval_pad_multiple: 32
