# The paper's teacher: SuperPoint + SuperGlue, implemented in icg_lightning.teachers so that
# magicleap's official checkpoints load with strict=True. Their licence forbids redistribution,
# so download them yourself from
#   https://github.com/magicleap/SuperGluePretrainedNetwork/tree/master/models/weights
# and point the two paths below at them (a missing file is an error naming the path).
_target_: icg_lightning.teachers.SuperPointSuperGlue
# Path to superpoint_v1.pth.
superpoint_weights: ${paths.root_dir}/weights/superpoint_v1.pth
# Path to superglue_outdoor.pth (driving / outdoor scenes) or superglue_indoor.pth.
superglue_weights: ${paths.root_dir}/weights/superglue_outdoor.pth
# K: keypoints kept per image (highest scores); every image is padded to K. The paper gives
# no K; 512 scales the 1024 of magicleap's match_pairs.py (at 640x480) to a 256x512 crop
# (0.43 of its area: about 440), and equals the packaged teacher's (aliked_lightglue.yaml).
max_keypoints: 512
# SuperPoint keypoint threshold (reference: 0.005).
detection_threshold: 0.005
# SuperPoint NMS radius in pixels (reference: 4).
nms_radius: 4
# Keypoints closer than this to the border are dropped (reference: 4).
remove_borders: 4
# SuperGlue Sinkhorn iterations (reference: 100).
sinkhorn_iterations: 100
# SuperPoint takes grayscale: must stay gray.
input_mode: gray
# Teacher resolution: null = input size; a float = scale factor; an int = long side in px.
resize: null
# Teacher cache (icg_lightning/teacher_cache.py): null runs the teacher on every training batch;
# a folder runs it once per training pair at the stored size and reuses its outputs, brought
# through each sample's crop / resize / y shift (the teacher then sees the clean image).
cache: null
# K of the stored pairs: more than max_keypoints, since a crop holds part of the image's points
cache_keypoints: 2048
