"""Frozen pretrained local-feature teachers (detector + matcher) that run offline.

``teacher(left, right)`` on ``[B,3,H,W]`` in ``[0,1]`` returns the ICG targets: keypoints,
masks, scores, interest maps and the ``[B,K+1,K+1]`` assignment (docs/contracts.md).
"""

from .base import LocalFeatures, Teacher, teacher_size
from .lightglue import AlikedLightGlue, DiskLightGlue, LightGlueTeacher, SuperPointLightGlue
from .superglue import SuperGlue, SuperPointSuperGlue
from .superpoint import SuperPoint
from .weights import TeacherWeightsError, packaged_weights, rename_lightglue_keys

__all__ = [
    "AlikedLightGlue",
    "DiskLightGlue",
    "LightGlueTeacher",
    "LocalFeatures",
    "SuperGlue",
    "SuperPoint",
    "SuperPointLightGlue",
    "SuperPointSuperGlue",
    "Teacher",
    "TeacherWeightsError",
    "packaged_weights",
    "rename_lightglue_keys",
    "teacher_size",
]
