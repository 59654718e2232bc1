"""A synthetic stereo set with exact ground truth, written in the SceneFlow layout.

A scene is a stack of planar layers: a slanted background plane that fills the view plus several
shapes (ellipses, star polygons, large slanted quadrilaterals) floating in front of it. Layer ``k``
carries a disparity plane ``d_k(x, y) = a_k x + b_k y + c_k`` in LEFT pixel coordinates (pixel
centres at integers, ``x_right = x_left - d``) and a texture glued to it, so a surface point is
named by its left coordinates. Both views are ray-cast, never warped:

* left pixel ``(x, y)``: every layer whose analytic mask holds ``(x, y)`` is a candidate;
* right pixel ``(x_r, y)``: layer ``k`` is hit at ``x = (x_r + b_k y + c_k) / (1 - a_k)``;

and the candidate with the largest disparity (nearest) wins in both views, which is the physical
z-order. The texture is then sampled bilinearly at the hit point. Hence warping the right image by
the left ground truth reproduces the left image on visible pixels up to bilinear resampling error,
and ``occ_left`` is exact: a left pixel is occluded when ``x - d < 0`` or a nearer layer covers
the continuous point ``(x - d, y)`` in the right view.

Textures are crops of the photos scikit-image ships (anti-aliased down-scaling, then magnified by
1.15-2.2 px per texel so the bilinear warp stays accurate), rotated and colour-jittered, plus
procedural value noise, smooth stripes and nearly flat gradients (about 7% of layers: texture-poor
regions are rare but present). Edges are point-sampled (no anti-aliasing) so that every pixel
belongs to exactly one surface and the ground truth stays exact.

The package has three parts: ``textures.py`` (what the surfaces look like), ``render.py`` (the
layers and the ray casting, :func:`make_pair`) and ``writer.py`` (the set on disk,
:func:`ensure_synthetic`).
"""

from .render import make_pair
from .textures import photo_textures
from .writer import MANIFEST_NAME, SYNTHETIC_VERSION, ensure_synthetic

__all__ = ["MANIFEST_NAME", "SYNTHETIC_VERSION", "ensure_synthetic", "make_pair", "photo_textures"]
