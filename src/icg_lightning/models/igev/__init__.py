"""IGEV-Stereo (Xu et al., CVPR 2023), the layout the stereo model zoos use.

- ``network.py``: :class:`IGEVStereo` (the ``features()`` / ``decode()`` split) and its loss;
- ``geometry.py``: the combined geometry encoding volume and its lookup, the 3-D aggregation;
- ``update.py``: the context encoder and the ConvGRU update block;
- ``convert.py``: official checkpoints -> this package's parameter names.
"""

from .convert import convert_official_state_dict
from .network import IGEVFeature, IGEVStereo, igev_sequence_loss

__all__ = ["IGEVFeature", "IGEVStereo", "convert_official_state_dict", "igev_sequence_loss"]
