"""The cross-view losses (paper eqs. 2 and 3) and the match-precision statistic.

All functions take the student's ``log P'`` ``[B, K+1, N+1]`` (dustbin last row/column, as
returned by the decoders of ``cross.py``), read only the entries of real keypoints plus the dustbins, and are
safe with ``-inf`` on padding: masked entries are replaced (``torch.where``) before any
``logsumexp``, so their gradient is exactly 0 and never NaN.

Batch reduction: each loss is computed per image and then averaged over the images that have at
least one term (an image without keypoints, or without any GT label, neither adds nor dilutes).
When no image has a term the result is a zero that still belongs to the graph.

Under mixed precision both losses run in float32 (:func:`~.assignment.in_float32`): a bfloat16
KL or NLL of near-one probabilities loses the small differences its gradient is made of.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .assignment import _FILL, in_float32, logsumexp, pair_mask

__all__ = ["cross_hard_loss", "cross_soft_loss", "match_precision_recall", "mutual_matches"]


@in_float32
def cross_soft_loss(
    log_p: Tensor, reference: Tensor, mask_l: Tensor, mask_r: Tensor, eps: float = 1e-12
) -> Tensor:
    """Paper eq. 2: row-wise plus column-wise KL(P || P') after normalising each to sum 1.

    ``(1/m) sum_i KL(P_i./|P_i.|, P'_i./|P'_i.|) + (1/n) sum_j KL(P_.j/|P_.j|, P'_.j/|P'_.j|)``;
    a row ``i`` runs over the ``n`` real columns and the dustbin column, a column ``j`` over the
    ``m`` real rows and the dustbin row. A row or column term with ``m = 0`` (resp. ``n = 0``)
    is 0.

    Args:
        log_p: student ``log P'`` ``[B, K+1, N+1]``.
        reference: teacher ``P`` ``[B, K+1, N+1]``, probabilities (any scale: it is normalised).
        mask_l, mask_r: ``[B, K]``, ``[B, N]`` bool, False on padding.
        eps: guards the normalisation of an all-zero teacher row (its KL is then 0).

    Returns:
        Scalar, float32 (or float64).
    """
    _check_layout(log_p, reference, mask_l, mask_r)
    valid = pair_mask(mask_l, mask_r)
    valid[:, -1, -1] = False  # the dustbin-dustbin corner is in no row or column of eq. 2
    safe_log = torch.where(valid, log_p, _FILL)
    ref = torch.where(valid, reference.to(log_p.dtype).clamp(min=0), 0.0)

    def kl(dim: int) -> Tensor:
        p = ref / ref.sum(dim, keepdim=True).clamp(min=eps)
        log_q = safe_log - logsumexp(safe_log, dim=dim, keepdim=True)
        terms = torch.xlogy(p, p) - p * torch.where(valid, log_q, 0.0)
        return terms.sum(dim)  # [B, N+1] for columns (dim 1), [B, K+1] for rows (dim 2)

    m, n = mask_l.sum(1), mask_r.sum(1)
    rows = (kl(2)[:, :-1] * mask_l).sum(1) / m.clamp(min=1)
    cols = (kl(1)[:, :-1] * mask_r).sum(1) / n.clamp(min=1)
    return _mean_over_images(rows + cols, (m > 0) | (n > 0), safe_log)


@in_float32
def cross_hard_loss(log_p: Tensor, target: Tensor) -> Tensor:
    """Paper eq. 3: balanced NLL over GT matches, unmatched-left and unmatched-right keypoints.

    ``-mean_{(i,j) in P^gt} log P'_ij - mean_{i in U_l} log P'_{i,n+1}
    - mean_{j in U_r} log P'_{m+1,j}``, each mean skipped when its set is empty.

    Args:
        log_p: student ``log P'`` ``[B, K+1, N+1]``.
        target: bool ``[B, K+1, N+1]`` from ``batched_ground_truth`` (matches in the
            ``K x N`` block, unmatched-left in the last column, unmatched-right in the last row).

    Returns:
        Scalar, float32 (or float64).
    """
    if target.shape != log_p.shape:
        raise ValueError(
            f"target {tuple(target.shape)} and log assignment {tuple(log_p.shape)} differ"
        )
    nll = -torch.where(target, log_p, 0.0)
    parts = [
        (nll[:, :-1, :-1].flatten(1), target[:, :-1, :-1].flatten(1)),
        (nll[:, :-1, -1], target[:, :-1, -1]),
        (nll[:, -1, :-1], target[:, -1, :-1]),
    ]
    per_image = log_p.new_zeros(log_p.shape[0])
    for values, members in parts:
        count = members.sum(1)
        per_image = per_image + values.sum(1) / count.clamp(min=1)
    has_any = target.flatten(1).any(1)
    return _mean_over_images(per_image, has_any, torch.where(target, log_p, 0.0))


@torch.no_grad()
def mutual_matches(assignment: Tensor, mask_l: Tensor, mask_r: Tensor) -> tuple[Tensor, Tensor]:
    """The mutual-argmax matches of an assignment.

    Left keypoint ``i`` is matched to right keypoint ``j`` when ``j`` is the argmax of row ``i``
    (dustbin included), ``j`` is a real column, and ``i`` is the argmax of column ``j`` (dustbin
    row included).

    Args:
        assignment: ``[B, K+1, N+1]`` probabilities or log probabilities (only argmaxes used).
        mask_l, mask_r: ``[B, K]``, ``[B, N]`` bool, False on padding.

    Returns:
        ``(best_col, matched)``: ``best_col`` ``[B, K]`` long, the argmax column of each left row
        (``N`` = dustbin); ``matched`` ``[B, K]`` bool, True where ``(i, best_col[i])`` is a
        mutual match of a real left keypoint.
    """
    valid = pair_mask(mask_l, mask_r)
    scores = torch.where(valid, assignment.float(), float("-inf"))
    k, n = mask_l.shape[1], mask_r.shape[1]
    best_col = scores[:, :k, :].argmax(dim=2)  # [B, K], n = dustbin
    best_row = scores[:, :, :n].argmax(dim=1)  # [B, N], k = dustbin
    padded_rows = torch.cat([best_row, best_row.new_full((best_row.shape[0], 1), -1)], dim=1)
    mutual = padded_rows.gather(1, best_col) == torch.arange(k, device=scores.device)
    return best_col, mask_l & (best_col < n) & mutual


def match_precision_recall(
    assignment: Tensor, target: Tensor, mask_l: Tensor, mask_r: Tensor
) -> tuple[Tensor, Tensor]:
    """Precision and recall of the mutual-argmax matches of an assignment against the GT.

    A left keypoint ``i`` predicts a match ``(i, j)`` when ``j = argmax`` of row ``i``
    (dustbin included) is a real column and ``i = argmax`` of column ``j`` (dustbin row
    included). Only left keypoints with a GT label (matched or unmatched-left) are scored.
    Pooled over the batch.

    Args:
        assignment: ``[B, K+1, N+1]`` probabilities or log probabilities (only argmaxes used).
        target: bool ``[B, K+1, N+1]`` GT.
        mask_l, mask_r: ``[B, K]``, ``[B, N]`` bool.

    Returns:
        ``(precision, recall)`` 0-dim float tensors; precision is correct / predicted (0 when
        nothing is predicted), recall is correct / GT matches (0 when there are none).
    """
    k, n = mask_l.shape[1], mask_r.shape[1]
    best_col, matched = mutual_matches(assignment, mask_l, mask_r)
    labelled = target[:, :k, :].any(dim=2)
    predicted = matched & labelled
    hit = target[:, :k, :].gather(2, best_col[..., None])[..., 0]
    correct = (predicted & hit).sum().float()
    precision = correct / predicted.sum().clamp(min=1)
    recall = correct / target[:, :k, :n].sum().clamp(min=1)
    return precision, recall


def _mean_over_images(per_image: Tensor, present: Tensor, graph_anchor: Tensor) -> Tensor:
    """Mean of ``per_image [B]`` over ``present [B]``; a graph-connected 0 if none is present."""
    if not bool(present.any()):
        return graph_anchor.sum() * 0.0
    return per_image[present].mean()


def _check_layout(log_p: Tensor, reference: Tensor, mask_l: Tensor, mask_r: Tensor) -> None:
    """Raise unless all inputs agree on ``[B, K+1, N+1]``."""
    b, k, n = mask_l.shape[0], mask_l.shape[1], mask_r.shape[1]
    expected = (b, k + 1, n + 1)
    for name, x in (("log_p", log_p), ("reference", reference)):
        if tuple(x.shape) != expected:
            raise ValueError(
                f"{name} must be [B,K+1,N+1] = {expected} for the masks given, got {tuple(x.shape)}"
            )
