"""Score matrix -> log assignment ``log P'`` ``[B, K+1, K+1]`` with a dustbin row and column.

Two forms, both in log space and both masking padded keypoints:

- :func:`log_sinkhorn` — SuperGlue's log-domain optimal transport with one learned dustbin score.
  Used whenever the cross-view decoder has attention layers. Chosen over LightGlue's
  dual-softmax + matchability because the paper's teacher (SuperGlue) produces its ``P`` this way,
  so student and teacher share the same parameterisation: rows of ``P'`` sum to 1 over their
  ``n+1`` entries, the dustbin row holds the unmatched mass of the right view, and eq. 3's dustbin
  terms ``P'_{i,n+1}``, ``P'_{m+1,j}`` are exactly SuperGlue's unmatched probabilities.
- :func:`log_dual_softmax` — a softmax over each (dustbin-augmented) row times a softmax over each
  column. Used for the paper's 0-layer ablation ("cosine similarities ... plus a softmax layer"):
  it is the plain softmax reading of that sentence that still yields one probability per pair and
  dustbin entries (``P'_{i,n+1}`` from the row softmax, ``P'_{m+1,j}`` from the column softmax).

Padded rows/columns come back as ``-inf`` (probability 0, as in the teacher contract), the
dustbin-dustbin corner too (no loss reads it). Inside the iterations padded entries hold a large
finite negative instead of ``-inf``: an all ``-inf`` logsumexp has a NaN gradient.

Under mixed precision (``trainer.precision=bf16-mixed``) both run in float32 (:func:`in_float32`):
bfloat16 keeps 8 bits of mantissa, too few for twenty rounds of logsumexp normalisation, and the
losses compare these log-probabilities with the teacher's float32 ones.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import torch
from torch import Tensor

__all__ = [
    "augment_with_dustbins",
    "autocast_off",
    "full_precision",
    "in_float32",
    "log_dual_softmax",
    "log_sinkhorn",
    "pair_mask",
    "SinkhornPotentials",
]

# The log-score of a masked entry, the one value every function of the heads fills with:
# exp(-1e4) is 0 in float32/float64, and 1e4 is far above any score the decoders produce.
_FILL = -1.0e4

_HALF_TYPES = (torch.float16, torch.bfloat16)


def exp_floor(dtype: torch.dtype) -> float:
    """The smallest argument whose ``exp`` is still a normal float of ``dtype``, plus 1
    (-86.3 in float32): ``exp_floored`` and ``logsumexp`` clamp at it.

    Why: on the CPU, PyTorch's ``exp`` of an argument whose result underflows (every masked
    ``_FILL`` entry, and ``-inf``) takes a slow path, with or without flushing denormals: on 2
    threads, an ``exp_`` of a ``[4, 145, 149]`` matrix of such values took 450-1500 us against
    18 us for ordinary ones, and ``torch.logsumexp`` of the default batch's padded couplings
    116-173 us against 64-70 us for ``logsumexp`` here. The clamped terms are below 3.2e-38
    either way, nothing next to the 1 that the largest term of each sum contributes.
    """
    return math.log(torch.finfo(dtype).tiny) + 1.0


def exp_floored(x: Tensor) -> Tensor:
    """``x.exp_()`` in place, with ``x`` first clamped at ``exp_floor`` on the CPU (no
    autograd). Other devices have no such slow path: there it is ``exp_`` alone."""
    if x.device.type == "cpu":
        x.clamp_min_(exp_floor(x.dtype))
    return x.exp_()


def logsumexp(x: Tensor, dim: int, keepdim: bool = False) -> Tensor:
    """``torch.logsumexp(x, dim)`` with each ``exp`` argument clamped at ``exp_floor``.

    The same steps as PyTorch's CPU ``logsumexp`` (the maximum, with an infinite one replaced
    by 0; the shifted exponentials summed; their log plus the maximum), so the values are the
    same bit for bit unless some sum of clamped terms reaches the rounding of the largest term
    (it cannot: that takes 10^30 of them). Its gradient is the softmax of ``x``, through the
    exponentials (the maximum is detached, as its two paths cancel), 0 for clamped entries.
    A slice of only ``-inf`` gives ``-inf``, as PyTorch's does. Off the CPU it is
    ``torch.logsumexp`` itself (one fused kernel, no slow path there).
    """
    if x.device.type != "cpu":
        return torch.logsumexp(x, dim, keepdim)
    top = x.amax(dim, keepdim=True).detach()
    empty = top == float("-inf")
    top = torch.where(top.isinf(), 0.0, top)
    shifted = (x - top).clamp_min(exp_floor(x.dtype))
    out = shifted.exp().sum(dim, keepdim=True).log().add(top).masked_fill(empty, float("-inf"))
    return out if keepdim else out.squeeze(dim)


def full_precision(x: Tensor) -> Tensor:
    """``x`` cast to float32 if it is a half type (what autocast produces), else ``x`` itself.

    float32 and float64 tensors come back unchanged (the same object: no copy, no autograd
    node), so the float32 path computes exactly what it computed before, and float64 tests
    (gradcheck) keep their precision.
    """
    return x.float() if x.dtype in _HALF_TYPES else x


def autocast_off(x: Tensor) -> torch.autocast:
    """A region where autocast is disabled on ``x``'s device, so ops run in their inputs' dtype.

    Outside autocast (the float32 path) it changes nothing.
    """
    return torch.autocast(x.device.type, enabled=False)


def in_float32(fn: Callable[..., Tensor]) -> Callable[..., Tensor]:
    """Run ``fn`` with autocast off and its half-precision tensor arguments cast to float32.

    For the computations that must not run in bfloat16 under ``bf16-mixed``: the assignment and
    the ICG losses. Other arguments (bool masks, float32 / float64 tensors, numbers) are passed
    as they are, so without autocast the call is exactly ``fn(*args, **kwargs)``.

    Checked under the CPU's autocast (``tests/test_fast_paths.py``: the terms' dtype is float32
    and their values within a few per cent of float32's). CUDA's autocast casts other ops than
    the CPU's and has not run in this project, for lack of a GPU;
    ``python -m icg_lightning.fast_check device=cuda`` checks the dtypes and differences there.
    """

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        tensors = [a for a in (*args, *kwargs.values()) if isinstance(a, Tensor)]
        args = tuple(full_precision(a) if isinstance(a, Tensor) else a for a in args)
        kwargs = {k: full_precision(v) if isinstance(v, Tensor) else v for k, v in kwargs.items()}
        with autocast_off(tensors[0]):
            return fn(*args, **kwargs)

    return wrapped


def pair_mask(mask_l: Tensor, mask_r: Tensor) -> Tensor:
    """Valid entries of the augmented matrix ``[B, K+1, N+1]``: real rows/cols plus dustbins."""
    ones = mask_l.new_ones(mask_l.shape[0], 1)
    rows = torch.cat([mask_l, ones], dim=1)
    cols = torch.cat([mask_r, ones], dim=1)
    return rows[:, :, None] & cols[:, None, :]


def augment_with_dustbins(scores: Tensor, bin_score: Tensor, valid: Tensor) -> Tensor:
    """Append a dustbin row and column holding ``bin_score``; invalid entries get a fill value.

    Args:
        scores: ``[B, K, N]`` pair scores.
        bin_score: scalar tensor (learned).
        valid: ``[B, K+1, N+1]`` from :func:`pair_mask`.

    Returns:
        ``[B, K+1, N+1]``.
    """
    b, k, n = scores.shape
    col = bin_score.expand(b, k, 1).to(scores.dtype)
    row = bin_score.expand(b, 1, n + 1).to(scores.dtype)
    augmented = torch.cat([torch.cat([scores, col], dim=2), row], dim=1)
    return augmented.masked_fill(~valid, _FILL)


@in_float32
def log_sinkhorn(
    scores: Tensor, bin_score: Tensor, mask_l: Tensor, mask_r: Tensor, iters: int = 20
) -> Tensor:
    """Log-domain Sinkhorn with dustbins (SuperGlue's optimal transport), padding-aware.

    Real rows get marginal 1, the dustbin row ``n`` and the dustbin column ``m`` (per image
    counts of real keypoints), everything divided by ``m + n`` during the iterations and
    multiplied back at the end, so that each real row and column of ``P'`` sums to ~1.

    Args:
        scores: ``[B, K, N]`` pair scores (padded entries arbitrary).
        bin_score: scalar learned dustbin score.
        mask_l: ``[B, K]`` bool, True for real left keypoints.
        mask_r: ``[B, N]`` bool, True for real right keypoints.
        iters: Sinkhorn iterations, backpropagated through as unrolled
            (:class:`SinkhornPotentials`, whose memory does not grow with them).

    Returns:
        ``log P'`` ``[B, K+1, N+1]``, ``-inf`` on padded rows/cols and on the corner; float32
        (or float64) whatever the dtype of ``scores``.
    """
    valid = pair_mask(mask_l, mask_r)
    couplings = augment_with_dustbins(scores, bin_score, valid)
    m = mask_l.sum(1).to(scores.dtype)
    n = mask_r.sum(1).to(scores.dtype)
    norm = -(m + n).clamp(min=1.0).log()
    fill = torch.full_like(norm, _FILL)
    # Marginals of the dustbins: n (resp. m); an empty side gives a dustbin of mass 0.
    bin_row = torch.where(n > 0, n.clamp(min=1.0).log() + norm, fill)
    bin_col = torch.where(m > 0, m.clamp(min=1.0).log() + norm, fill)
    log_mu = torch.cat([torch.where(mask_l, norm[:, None], _FILL), bin_row[:, None]], dim=1)
    log_nu = torch.cat([torch.where(mask_r, norm[:, None], _FILL), bin_col[:, None]], dim=1)
    u, v = SinkhornPotentials.apply(couplings, log_mu, log_nu, iters)
    log_p = couplings + u[:, :, None] + v[:, None, :] - norm[:, None, None]
    return _finalise(log_p, valid)


def _logsumexp_into(work: Tensor, x: Tensor, y: Tensor, dim: int) -> Tensor:
    """``logsumexp(x + y, dim)`` for finite ``x + y`` computed in ``work`` (``x``'s shape), in
    :func:`logsumexp`'s steps: the same values bit for bit, without autograd."""
    w = torch.add(x, y, out=work)
    top = w.amax(dim, keepdim=True)
    w.sub_(top).clamp_min_(exp_floor(w.dtype)).exp_()
    return w.sum(dim, keepdim=True).log_().add_(top).squeeze(dim)


class SinkhornPotentials(torch.autograd.Function):
    """The potentials ``u`` ``[B, M]``, ``v`` ``[B, N]`` after ``iters`` log-domain Sinkhorn
    iterations on ``couplings`` ``[B, M, N]``, with the gradient of the unrolled iterations.

    ``u_t = log_mu - LSE_j(C + v_{t-1})``, ``v_t = log_nu - LSE_i(C + u_t)``, ``u_0 = v_0 = 0``.

    The forward keeps only the potentials and the log-sums of every iteration (``2 iters``
    vectors); the backward recomputes each iteration's softmax from ``C`` and them, in the
    order autograd's ``logsumexp`` backward would, so the gradient is the unrolled one (not an
    implicit-function approximation), equal to autograd's up to float rounding
    (``tests/test_icg_cross.py``). Why not let autograd unroll it: its ``logsumexp`` keeps
    its ``[B, M, N]`` input for every half-iteration, 40 matrices at the default 20 iterations:
    at ``B=8``, ``K=512`` the peak memory of a forward + backward was 419 MB that way and 62 MB
    this way (CPU resident set). On the CPU, at the default batch's size (``[4, 145, 149]``,
    2 threads), forward + backward took 15.3 ms against 18.8 ms; inside the whole heads'
    step the difference was within the machine's noise (0 to 5 ms of 0.16-0.20 s).
    """

    @staticmethod
    def forward(ctx, couplings: Tensor, log_mu: Tensor, log_nu: Tensor, iters: int):
        u, v = torch.zeros_like(log_mu), torch.zeros_like(log_nu)
        history: list[tuple[Tensor, Tensor, Tensor, Tensor]] = []  # (u_t, v_t, row, col)
        # On the CPU, with finite couplings (the heads' masked entries are a finite fill), each
        # log-sum runs in place on one work matrix: ``logsumexp``'s steps without its infinity
        # handling, which finite sums never need, and without a new matrix per step. The same
        # values bit for bit; the forward took 3.3 against 4.2 ms on the default batch's
        # ``[4, 145, 149]`` (2 threads). No autograd runs here, so in place is safe.
        if couplings.device.type == "cpu" and bool(torch.isfinite(couplings).all()):
            work = torch.empty_like(couplings)

            def lse(potential: Tensor, dim: int) -> Tensor:
                return _logsumexp_into(work, couplings, potential, dim)

        else:

            def lse(potential: Tensor, dim: int) -> Tensor:
                return logsumexp(couplings + potential, dim)

        for _ in range(iters):
            row = lse(v[:, None, :], 2)
            u = log_mu - row
            col = lse(u[:, :, None], 1)
            v = log_nu - col
            history.append((u, v, row, col))
        ctx.iters = iters
        if iters:
            ctx.save_for_backward(couplings, *(torch.stack(x) for x in zip(*history)))
        return u, v

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_u: Tensor, grad_v: Tensor):
        if ctx.iters == 0:  # u = v = 0: constants
            return None, None, None, None
        couplings, us, vs, row_lse, col_lse = ctx.saved_tensors
        grad_c = torch.zeros_like(couplings)
        # The marginals are constants in the heads (they depend on the masks only): their
        # gradients are summed only when asked for (gradcheck asks).
        need_mu, need_nu = ctx.needs_input_grad[1], ctx.needs_input_grad[2]
        grad_mu = torch.zeros_like(grad_u) if need_mu else None
        grad_nu = torch.zeros_like(grad_v) if need_nu else None
        du, dv = grad_u.clone(), grad_v.clone()
        work = torch.empty_like(couplings)
        for t in range(ctx.iters - 1, -1, -1):
            # v_t = log_nu - LSE_i(C + u_t): the column softmax of C + u_t, weighted by dv.
            if need_nu:
                grad_nu += dv
            w = torch.add(couplings, us[t][:, :, None], out=work)
            exp_floored(w.sub_(col_lse[t][:, None, :])).mul_(dv[:, None, :])
            grad_c -= w
            du -= w.sum(2)
            # u_t = log_mu - LSE_j(C + v_{t-1}): the row softmax of C + v_{t-1}, weighted by du.
            if need_mu:
                grad_mu += du
            if t > 0:
                w = torch.add(couplings, vs[t - 1][:, None, :], out=work)
            else:
                w = work.copy_(couplings)
            exp_floored(w.sub_(row_lse[t][:, :, None])).mul_(du[:, :, None])
            grad_c -= w
            dv = -w.sum(1)
            du = torch.zeros_like(du)  # u_{t-1} reaches the output only through v_{t-1}
        return grad_c, grad_mu, grad_nu, None


@in_float32
def log_dual_softmax(scores: Tensor, bin_score: Tensor, mask_l: Tensor, mask_r: Tensor) -> Tensor:
    """Dual softmax over the dustbin-augmented scores, padding-aware.

    ``P'_ij = softmax_row(S~)_ij * softmax_col(S~)_ij`` for real pairs, ``P'_{i,n+1}`` the row
    softmax's dustbin entry, ``P'_{m+1,j}`` the column softmax's dustbin entry.

    Args:
        scores: ``[B, K, N]`` pair scores.
        bin_score: scalar learned dustbin score.
        mask_l, mask_r: ``[B, K]``, ``[B, N]`` bool, True for real keypoints.

    Returns:
        ``log P'`` ``[B, K+1, N+1]``, ``-inf`` on padded rows/cols and on the corner; float32
        (or float64) whatever the dtype of ``scores``.
    """
    valid = pair_mask(mask_l, mask_r)
    augmented = augment_with_dustbins(scores, bin_score, valid)
    by_row = augmented.log_softmax(dim=2)
    by_col = augmented.log_softmax(dim=1)
    k, n = scores.shape[1], scores.shape[2]
    pairs = by_row[:, :k, :n] + by_col[:, :k, :n]
    top = torch.cat([pairs, by_row[:, :k, n:]], dim=2)
    log_p = torch.cat([top, by_col[:, k:, :]], dim=1)
    return _finalise(log_p, valid)


def _finalise(log_p: Tensor, valid: Tensor) -> Tensor:
    """Set padded rows/cols and the dustbin corner to ``-inf`` (probability 0)."""
    invalid = ~valid
    invalid[:, -1, -1] = True
    return log_p.masked_fill(invalid, float("-inf"))
