"""Intra-view decoder ``D_intra`` and the intra-view focal loss (paper section 3.1).

The decoder reads the stride-``s`` unary features of one view and predicts interest-point logits
at input resolution. The target is the teacher's interest map ``M`` before NMS (paper 3.1: the
keypoints are "filtered from M by non maximum suppression"): every pixel whose detector score
passes the detection threshold (``icg.intra_target=interest``, the default). The map of the kept
post-NMS keypoints alone (``icg.intra_target=keypoints``, :func:`keypoint_map`) is 0.2 % positive
on a training crop and stays available for comparison. The paper only says "a stack of two bottleneck convolutional blocks"; the block used here
is the ResNet bottleneck (1x1 reduce to C/4, 3x3, 1x1 expand, identity shortcut), because that is
what "bottleneck block" means in the stereo backbones this head is attached to. The head after it
follows SuperPoint's detector head: one 1x1 convolution to ``s*s`` logits per cell, rearranged to
full resolution by a pixel shuffle (SuperPoint's extra "no interest point" dustbin channel is not
needed with a per-pixel sigmoid).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from kornia.losses import binary_focal_loss_with_logits
from torch import Tensor, nn

from .assignment import in_float32

__all__ = [
    "INTRA_TARGETS",
    "FOCAL_NORMALIZATIONS",
    "Bottleneck",
    "IntraDecoder",
    "check_resolution",
    "focal_loss",
    "intra_loss",
    "keypoint_map",
]

INTRA_TARGETS = ("interest", "keypoints")
FOCAL_NORMALIZATIONS = ("pixels", "positives")


class Bottleneck(nn.Module):
    """ResNet bottleneck block at constant width: ``x + f(x)``, then ReLU.

    Args:
        channels: input and output channels ``C``.
        mid_channels: width of the 3x3 convolution (default ``max(C // 4, 16)``).

    Shape:
        ``[B, C, h, w] -> [B, C, h, w]``.
    """

    def __init__(self, channels: int, mid_channels: int | None = None) -> None:
        super().__init__()
        mid = mid_channels or max(channels // 4, 16)
        self.body = nn.Sequential(
            nn.Conv2d(channels, mid, 1, bias=False),
            nn.BatchNorm2d(mid),
            nn.ReLU(inplace=True),
            nn.Conv2d(mid, mid, 3, padding=1, bias=False),
            nn.BatchNorm2d(mid),
            nn.ReLU(inplace=True),
            nn.Conv2d(mid, channels, 1, bias=False),
            nn.BatchNorm2d(channels),
        )
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        # The sum in place on the body's output (its last BatchNorm keeps its input, not its
        # output, for the backward): no new full-size map. The same values bit for bit.
        out = self.body(x)
        return self.act(out.add_(x))


class IntraDecoder(nn.Module):
    """``D_intra``: bottleneck blocks on the unary features, then full-resolution interest logits.

    Args:
        in_channels: channels ``C`` of the unary features.
        num_layers: number of stacked bottleneck blocks (paper: 2; ablation 1, 2, 4). 0 is allowed
            and leaves only the linear head.
        feature_stride: stride ``s`` of the features with respect to the input image.
        prior: initial interest probability; the head's bias is set to ``log(prior / (1 - prior))``
            as in the focal-loss paper, so that the many negatives do not swamp the first steps.

    Shape:
        ``[B, C, H/s, W/s] -> [B, 1, H, W]`` logits.
    """

    def __init__(
        self, in_channels: int, num_layers: int = 2, feature_stride: int = 4, prior: float = 0.01
    ) -> None:
        super().__init__()
        if num_layers < 0:
            raise ValueError(f"intra_layers must be >= 0, got {num_layers}")
        if feature_stride < 1:
            raise ValueError(f"feature_stride must be >= 1, got {feature_stride}")
        self.feature_stride = feature_stride
        self.blocks = nn.Sequential(*[Bottleneck(in_channels) for _ in range(num_layers)])
        self.head = nn.Conv2d(in_channels, feature_stride * feature_stride, 1)
        nn.init.constant_(self.head.bias, math.log(prior / (1.0 - prior)))
        self.shuffle = nn.PixelShuffle(feature_stride)

    def forward(self, feats: Tensor) -> Tensor:
        """Interest logits ``[B, 1, H, W]`` from features ``[B, C, H/s, W/s]``.

        On the CPU the blocks run in channels_last (NHWC) whatever layout the features come in:
        oneDNN's convolutions reorder NCHW inputs on every call, and the decoder's forward +
        backward on both views of the default batch (2 x 4 x 128 x 32 x 64) took 42 ms NHWC
        against 49 ms NCHW (2 threads). The values are the same up to the summation order
        (``tests/test_icg_intra.py``). On a GPU the layout is left to ``fast.channels_last``,
        which converts the weights as well: what is faster there depends on the precision and
        has not been measured.
        """
        if feats.device.type == "cpu":
            feats = feats.contiguous(memory_format=torch.channels_last)
        return self.shuffle(self.head(self.blocks(feats)))


@in_float32
def focal_loss(
    logits: Tensor,
    target: Tensor,
    alpha: float = 0.25,
    gamma: float = 2.0,
    normalize: str = "pixels",
) -> Tensor:
    """Binary focal loss on logits (Lin et al. 2017), averaged per image, then over the batch.

    ``FL = -alpha_t (1 - p_t)^gamma log(p_t)`` with ``alpha_t = alpha`` on positives (target 1)
    and ``1 - alpha`` on negatives. This is kornia's ``binary_focal_loss_with_logits`` convention
    (and torchvision's ``sigmoid_focal_loss``): with the default 0.25 the rare positives get the
    SMALLER weight, as in RetinaNet, because the ``(1 - p_t)^gamma`` factor already down-weights the
    easy negatives.

    Args:
        logits: ``[B, 1, H, W]`` raw scores.
        target: ``[B, 1, H, W]`` in ``[0, 1]`` (the teacher's interest map).
        alpha: weight of the positive term.
        gamma: focusing exponent.
        normalize: ``"pixels"``: the sum over an image divided by its ``H*W`` (the paper's
            plain focal loss; with every image the same size this is the mean over ``B*H*W``);
            ``"positives"``: divided by the image's number of positives (at least 1), as
            RetinaNet normalises by the anchors assigned to objects, which makes the loss's scale
            independent of how sparse the map is.

    Returns:
        Scalar: the mean over the batch of each image's normalised sum. Computed in float32
        under mixed precision (:func:`~.assignment.in_float32`): the decoder's bfloat16 logits
        are cast up, since the loss is a mean over every pixel of mostly tiny terms (the easy
        negatives' ``(1 - p_t)^gamma log(p_t)``), which bfloat16 sums badly.
    """
    if logits.shape != target.shape:
        raise ValueError(
            f"interest logits and map must have the same shape, got {tuple(logits.shape)} "
            f"and {tuple(target.shape)}"
        )
    if normalize not in FOCAL_NORMALIZATIONS:
        raise ValueError(
            f"focal normalize must be one of {FOCAL_NORMALIZATIONS}, got {normalize!r}"
        )
    target = target.to(logits.dtype)
    if torch.is_grad_enabled() and logits.requires_grad:
        per_image = _FocalSums.apply(logits, target, alpha, gamma)
    else:
        per_image = focal_terms(logits, target, alpha, gamma).flatten(1).sum(1)
    if normalize == "pixels":
        count = torch.full_like(per_image, float(logits[0].numel()))
    else:
        count = target.flatten(1).sum(1).clamp(min=1.0)
    return (per_image / count).mean()


def focal_terms(logits: Tensor, target: Tensor, alpha: float, gamma: float) -> Tensor:
    """The per-pixel focal loss ``[B,1,H,W]``, kornia's ``binary_focal_loss_with_logits``
    (``reduction="none"``): the reference :class:`_FocalSums` is tested against."""
    return binary_focal_loss_with_logits(logits, target, alpha=alpha, gamma=gamma, reduction="none")


class _FocalSums(torch.autograd.Function):
    """Per-image sums ``[B]`` of the focal terms, with their gradient written in closed form.

    With ``p = sigmoid(x)``, ``lp = log p`` and ``ln = log(1 - p)`` (both ``logsigmoid``, as
    kornia computes them), a pixel's loss is ``-a t (1-p)^g lp - (1-a)(1-t) p^g ln`` and its
    derivative ``-a t (1-p)^g ((1-p) - g p lp) - (1-a)(1-t) p^g (g (1-p) ln - p)``. The forward
    computes both in one pass over the pixels and keeps the derivative; autograd through
    kornia's expression would record about 25 operations on the full-resolution map and run their
    backward one by one. On two views of 4x1x128x256 (the bench's batch, 2 CPU threads) the
    loss's forward + backward took 2.0 against 3.7 ms (one process, the two in turn, medians of
    37 calls). In float64 the two agree to 1e-12 in value and gradient, in float32 to 1e-6
    (``tests/test_icg_intra.py``). The target gets no gradient (it is the teacher's map).
    Without autograd, :func:`focal_loss` sums kornia's expression itself.
    """

    @staticmethod
    def forward(ctx, logits: Tensor, target: Tensor, alpha: float, gamma: float) -> Tensor:
        log_p = F.logsigmoid(logits)
        log_q = F.logsigmoid(-logits)  # log(1 - p), accurate where p is near 1
        p, q = log_p.exp(), log_q.exp()
        neg_t = 1.0 - target
        pos_w = (gamma * log_q).exp_().mul_(target).mul_(alpha)  # a t (1-p)^g
        neg_w = (gamma * log_p).exp_().mul_(neg_t).mul_(1.0 - alpha)  # (1-a)(1-t) p^g
        loss = (pos_w * log_p).add_(neg_w * log_q).neg_()
        grad = pos_w.mul_(q - gamma * p * log_p)
        grad.add_(neg_w.mul_(gamma * q * log_q - p)).neg_()
        ctx.save_for_backward(grad)
        return loss.flatten(1).sum(1)

    @staticmethod
    def backward(ctx, grad_sums: Tensor):
        (grad,) = ctx.saved_tensors
        shape = (-1,) + (1,) * (grad.ndim - 1)
        return grad * grad_sums.view(shape), None, None, None


def keypoint_map(keypoints: Tensor, mask: Tensor, height: int, width: int) -> Tensor:
    """The post-NMS target: 1 at the rounded pixel of every valid keypoint, 0 elsewhere.

    Args:
        keypoints: ``[B,K,2]`` (x, y) input pixels.
        mask: ``[B,K]`` bool, False on padding.
        height, width: the input size.

    Returns:
        ``[B,1,height,width]`` float.
    """
    b = keypoints.shape[0]
    xy = keypoints.round().long()
    col, row = xy[..., 0].clamp(0, width - 1), xy[..., 1].clamp(0, height - 1)
    flat = torch.zeros(b, height * width, device=keypoints.device)
    index = (row * width + col).masked_fill(~mask, 0)
    flat.scatter_add_(1, index, mask.float())
    return (flat > 0).float().view(b, 1, height, width)


def intra_loss(
    logits_l: Tensor,
    logits_r: Tensor,
    interest_l: Tensor,
    interest_r: Tensor,
    alpha: float = 0.25,
    gamma: float = 2.0,
    normalize: str = "pixels",
) -> Tensor:
    """``L_intra = 0.5 FL(M'_l, M_l) + 0.5 FL(M'_r, M_r)`` (paper eq. 1).

    Args:
        logits_l, logits_r: predicted interest logits ``M'`` ``[B, 1, H, W]``.
        interest_l, interest_r: the teacher's interest maps ``M`` ``[B, 1, H, W]``.
        alpha, gamma, normalize: focal-loss parameters (see :func:`focal_loss`).

    Returns:
        Scalar loss.
    """
    left = focal_loss(logits_l, interest_l, alpha, gamma, normalize)
    right = focal_loss(logits_r, interest_r, alpha, gamma, normalize)
    return 0.5 * left + 0.5 * right


def check_resolution(feats: Tensor, interest: Tensor, stride: int) -> None:
    """Raise if ``interest`` is not exactly ``stride`` times the feature resolution."""
    expected = (feats.shape[-2] * stride, feats.shape[-1] * stride)
    if tuple(interest.shape[-2:]) != expected:
        raise ValueError(
            f"interest map is {tuple(interest.shape[-2:])} but features {tuple(feats.shape[-2:])} "
            f"at stride {stride} give {expected}; crop or pad inputs to a multiple of {stride}"
        )
