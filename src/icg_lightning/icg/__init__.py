"""ICGNet's training-only heads and losses (paper section 3).

- :class:`ICGHeads` (``heads.py``): the module the LightningModule instantiates from ``conf/icg/``.
- ``intra.py``: ``D_intra`` and the focal ``L_intra``.
- ``cross.py`` + ``assignment.py``: ``D_cross`` (attention decoder, or the cosine assignment of
  the 0-layer ablation) and its assignment ``log P'``.
- ``matching.py``: ground-truth matches / unmatched keypoints from the disparity.
- ``losses.py``: ``L_cross_soft`` (eq. 2), ``L_cross_hard`` (eq. 3), match precision.
"""

from .cross import AttentionDecoder, CosineAssignment, make_cross_decoder, sample_descriptors
from .heads import ICGHeads, trim_keypoint_padding
from .intra import IntraDecoder, focal_loss, intra_loss
from .losses import cross_hard_loss, cross_soft_loss, match_precision_recall
from .matching import batched_ground_truth, ground_truth_matches, left_occlusion, target_to_indices

__all__ = [
    "trim_keypoint_padding",
    "ICGHeads",
    "AttentionDecoder",
    "CosineAssignment",
    "make_cross_decoder",
    "IntraDecoder",
    "batched_ground_truth",
    "cross_hard_loss",
    "cross_soft_loss",
    "focal_loss",
    "ground_truth_matches",
    "intra_loss",
    "left_occlusion",
    "match_precision_recall",
    "sample_descriptors",
    "target_to_indices",
]
